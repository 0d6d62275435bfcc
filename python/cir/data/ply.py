"""A small binary PLY writer in the flavour BOP models use.

Vertices carry position, normal and either ``texture_u``/``texture_v`` (with a
``comment TextureFile`` line naming the image) or ``red``/``green``/``blue``,
so that the BOP toolkit and trimesh both read the files back.
"""
from __future__ import annotations

import numpy as np
import trimesh


def write_ply(path: str, mesh: trimesh.Trimesh, texture_file: str | None = None) -> None:
    """Write ``mesh`` (units unchanged) as binary little-endian PLY."""
    if len(mesh.faces) == 0:
        raise ValueError(f"{path}: refusing to write a mesh without faces")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    columns = [mesh.vertices, mesh.vertex_normals]
    kind = mesh.visual.kind
    if kind == "texture" and texture_file is not None and mesh.visual.uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
        columns.append(mesh.visual.uv)
    elif kind in ("vertex", "face"):
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        columns.append(mesh.visual.vertex_colors[:, :3])  # face colours are averaged onto vertices
    else:
        texture_file = None
    vertices = np.zeros(len(mesh.vertices), dtype=fields)
    i = 0
    for col in columns:
        col = np.asarray(col)
        for j in range(col.shape[1]):
            vertices[fields[i][0]] = col[:, j]
            i += 1
    faces = np.zeros(len(mesh.faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = mesh.faces
    kinds = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by cir"]
    if texture_file is not None:
        header.append(f"comment TextureFile {texture_file}")
    header.append(f"element vertex {len(vertices)}")
    header += [f"property {kinds[t]} {name}" for name, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vertices.tobytes())
        f.write(faces.tobytes())
