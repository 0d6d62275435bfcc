"""Shared hypothesis strategies for the file-reader fuzz tests: byte-level edits of a valid file."""
from hypothesis import strategies as st


def edits(tokens: list[bytes]):
    """Up to 6 (position, insert|delete|replace, bytes) edits; ``tokens`` are the format's telling bytes."""
    chunk = st.binary(min_size=1, max_size=4) | st.sampled_from(tokens)
    return st.lists(st.tuples(st.integers(0, 10 ** 6), st.sampled_from(["insert", "delete", "replace"]), chunk),
                    min_size=1, max_size=6)


def mutate(data: bytes, changes) -> bytes:
    out = bytearray(data)
    for pos, op, chunk in changes:
        at = pos % (len(out) + 1)
        if op == "insert":
            out[at:at] = chunk
        elif op == "delete":
            del out[at:at + len(chunk)]
        else:
            out[at:at + len(chunk)] = chunk
    return bytes(out)
