"""State-dict compatibility with the authors' released checkpoints (paper config).

The table below is the parameter name -> shape list of the authors' ``RaftSe3``
(pose_models/raftse3.py, configs/base.gin: hdim = cdim = fdim = 128,
solver_method "BD-PnP"), written down by instantiating their module tree. The
RGB models ("Modified BD-PnP") add the ``agg`` head and two correlation planes.
"""
import pytest
import torch

from cir.model import CIRNetwork, NetworkConfig, NetworkEstimator, load_network, load_state_dict_compat, save
from cir.model.checkpoint import load_into, warm_start

AUTHORS_RGBD = {
    "fnet.conv1.weight": (32, 3, 7, 7),
    "fnet.conv1.bias": (32,),
    "fnet.layer1.0.conv1.weight": (32, 32, 3, 3),
    "fnet.layer1.0.conv1.bias": (32,),
    "fnet.layer1.0.conv2.weight": (32, 32, 3, 3),
    "fnet.layer1.0.conv2.bias": (32,),
    "fnet.layer1.1.conv1.weight": (32, 32, 3, 3),
    "fnet.layer1.1.conv1.bias": (32,),
    "fnet.layer1.1.conv2.weight": (32, 32, 3, 3),
    "fnet.layer1.1.conv2.bias": (32,),
    "fnet.layer2.0.conv1.weight": (64, 32, 3, 3),
    "fnet.layer2.0.conv1.bias": (64,),
    "fnet.layer2.0.conv2.weight": (64, 64, 3, 3),
    "fnet.layer2.0.conv2.bias": (64,),
    "fnet.layer2.0.downsample.0.weight": (64, 32, 1, 1),
    "fnet.layer2.0.downsample.0.bias": (64,),
    "fnet.layer2.1.conv1.weight": (64, 64, 3, 3),
    "fnet.layer2.1.conv1.bias": (64,),
    "fnet.layer2.1.conv2.weight": (64, 64, 3, 3),
    "fnet.layer2.1.conv2.bias": (64,),
    "fnet.layer3.0.conv1.weight": (128, 64, 3, 3),
    "fnet.layer3.0.conv1.bias": (128,),
    "fnet.layer3.0.conv2.weight": (128, 128, 3, 3),
    "fnet.layer3.0.conv2.bias": (128,),
    "fnet.layer3.0.downsample.0.weight": (128, 64, 1, 1),
    "fnet.layer3.0.downsample.0.bias": (128,),
    "fnet.layer3.1.conv1.weight": (128, 128, 3, 3),
    "fnet.layer3.1.conv1.bias": (128,),
    "fnet.layer3.1.conv2.weight": (128, 128, 3, 3),
    "fnet.layer3.1.conv2.bias": (128,),
    "fnet.conv2.weight": (128, 128, 1, 1),
    "fnet.conv2.bias": (128,),
    "cnet.conv1.weight": (32, 6, 7, 7),
    "cnet.conv1.bias": (32,),
    "cnet.layer1.0.conv1.weight": (32, 32, 3, 3),
    "cnet.layer1.0.conv1.bias": (32,),
    "cnet.layer1.0.conv2.weight": (32, 32, 3, 3),
    "cnet.layer1.0.conv2.bias": (32,),
    "cnet.layer1.1.conv1.weight": (32, 32, 3, 3),
    "cnet.layer1.1.conv1.bias": (32,),
    "cnet.layer1.1.conv2.weight": (32, 32, 3, 3),
    "cnet.layer1.1.conv2.bias": (32,),
    "cnet.layer2.0.conv1.weight": (64, 32, 3, 3),
    "cnet.layer2.0.conv1.bias": (64,),
    "cnet.layer2.0.conv2.weight": (64, 64, 3, 3),
    "cnet.layer2.0.conv2.bias": (64,),
    "cnet.layer2.0.downsample.0.weight": (64, 32, 1, 1),
    "cnet.layer2.0.downsample.0.bias": (64,),
    "cnet.layer2.1.conv1.weight": (64, 64, 3, 3),
    "cnet.layer2.1.conv1.bias": (64,),
    "cnet.layer2.1.conv2.weight": (64, 64, 3, 3),
    "cnet.layer2.1.conv2.bias": (64,),
    "cnet.layer3.0.conv1.weight": (128, 64, 3, 3),
    "cnet.layer3.0.conv1.bias": (128,),
    "cnet.layer3.0.conv2.weight": (128, 128, 3, 3),
    "cnet.layer3.0.conv2.bias": (128,),
    "cnet.layer3.0.downsample.0.weight": (128, 64, 1, 1),
    "cnet.layer3.0.downsample.0.bias": (128,),
    "cnet.layer3.1.conv1.weight": (128, 128, 3, 3),
    "cnet.layer3.1.conv1.bias": (128,),
    "cnet.layer3.1.conv2.weight": (128, 128, 3, 3),
    "cnet.layer3.1.conv2.bias": (128,),
    "cnet.conv2.weight": (256, 128, 1, 1),
    "cnet.conv2.bias": (256,),
    "update.corr_encoder.0.weight": (128, 196, 1, 1),
    "update.corr_encoder.0.bias": (128,),
    "update.corr_encoder.2.weight": (128, 128, 3, 3),
    "update.corr_encoder.2.bias": (128,),
    "update.flow_encoder.0.weight": (128, 3, 7, 7),
    "update.flow_encoder.0.bias": (128,),
    "update.flow_encoder.2.weight": (64, 128, 3, 3),
    "update.flow_encoder.2.bias": (64,),
    "update.dz_encoder.0.weight": (128, 1, 7, 7),
    "update.dz_encoder.0.bias": (128,),
    "update.dz_encoder.2.weight": (64, 128, 3, 3),
    "update.dz_encoder.2.bias": (64,),
    "update.weight.0.weight": (128, 128, 3, 3),
    "update.weight.0.bias": (128,),
    "update.weight.2.weight": (3, 128, 3, 3),
    "update.weight.2.bias": (3,),
    "update.delta.0.weight": (128, 128, 3, 3),
    "update.delta.0.bias": (128,),
    "update.delta.2.weight": (3, 128, 3, 3),
    "update.delta.2.bias": (3,),
    "update.gru.convz.weight": (128, 512, 3, 3),
    "update.gru.convz.bias": (128,),
    "update.gru.convr.weight": (128, 512, 3, 3),
    "update.gru.convr.bias": (128,),
    "update.gru.convq.weight": (128, 512, 3, 3),
    "update.gru.convq.bias": (128,),
}

AUTHORS_RGB_CHANGES = {
    "update.corr_encoder.0.weight": (128, 198, 1, 1),
    "agg.conv1.weight": (128, 128, 3, 3),
    "agg.conv1.bias": (128,),
    "agg.conv2.weight": (128, 128, 3, 3),
    "agg.conv2.bias": (128,),
    "agg.eta.0.weight": (1, 128, 3, 3),
    "agg.eta.0.bias": (1,),
}
AUTHORS_RGB = {**AUTHORS_RGBD, **AUTHORS_RGB_CHANGES}


def _released(table, prefix="module."):
    """A state dict as the authors' DDP training saved it: random values, their names and shapes."""
    g = torch.Generator().manual_seed(1)
    return {prefix + k: torch.randn(s, generator=g) for k, s in table.items()}


@pytest.mark.parametrize("rgb_only,entries,numel", [(False, 90, 3868006), (True, 96, 4164583)])
def test_paper_network_has_the_authors_size(rgb_only, entries, numel):
    # the authors' released checkpoints: 90 entries, 3,868,006 numbers (RGB-D); 96, 4,164,583 (RGB)
    sd = CIRNetwork(NetworkConfig.paper(rgb_only=rgb_only)).state_dict()
    assert (len(sd), sum(v.numel() for v in sd.values())) == (entries, numel)


@pytest.mark.parametrize("rgb_only,table", [(False, AUTHORS_RGBD), (True, AUTHORS_RGB)])
def test_paper_names_and_shapes(rgb_only, table):
    net = CIRNetwork(NetworkConfig.paper(rgb_only=rgb_only))
    assert {k: tuple(v.shape) for k, v in net.state_dict().items()} == table


@pytest.mark.parametrize("rgb_only,table", [(False, AUTHORS_RGBD), (True, AUTHORS_RGB)])
def test_released_state_dict_loads_strict(rgb_only, table, tmp_path):
    sd = _released(table)
    path = tmp_path / "released.pth"
    torch.save(sd, path)
    stripped = load_state_dict_compat(path)
    assert set(stripped) == set(table)
    net = CIRNetwork(NetworkConfig.paper(rgb_only=rgb_only))
    net.load_state_dict(stripped, strict=True)
    for k, v in net.state_dict().items():
        assert torch.equal(v, sd["module." + k])
    # from a path with no config: paper with the authors' conventions, RGB inferred from the agg keys
    loaded = load_network(path)
    assert loaded.config == NetworkConfig.paper(rgb_only=rgb_only, conventions="authors")
    assert torch.equal(loaded.update.gru.convq.weight, sd["module.update.gru.convq.weight"])
    est = NetworkEstimator.from_checkpoint(path)
    assert not est.network.training and est.config.rgb_only == rgb_only


def test_wrong_shape_is_named():
    sd = load_state_dict_compat(_released(AUTHORS_RGBD))
    sd["update.gru.convz.weight"] = torch.zeros(128, 384, 3, 3)
    with pytest.raises(ValueError, match=r"update\.gru\.convz\.weight: checkpoint \(128, 384, 3, 3\), network \(128, 512, 3, 3\)"):
        load_into(CIRNetwork(NetworkConfig.paper()), sd)


def test_missing_and_unexpected_keys_are_named():
    sd = load_state_dict_compat(_released(AUTHORS_RGB))
    with pytest.raises(ValueError, match=r"unexpected keys \['agg\.conv1\.bias'"):
        load_network(sd, config=NetworkConfig.paper(rgb_only=False))
    del sd["fnet.conv2.bias"]
    with pytest.raises(ValueError, match=r"missing keys \['fnet\.conv2\.bias'\]"):
        load_network(sd)


def test_not_a_state_dict(tmp_path):
    with pytest.raises(ValueError, match="not a tensor"):
        load_state_dict_compat({"fnet.conv1.weight": [1, 2, 3]})
    with pytest.raises(FileNotFoundError, match="no checkpoint file"):
        load_state_dict_compat(tmp_path / "nope.pth")
    with pytest.raises(TypeError, match="path_or_dict"):
        load_state_dict_compat(42)


def test_save_round_trip_keeps_config(tmp_path):
    cfg = NetworkConfig.small(rgb_only=True)
    net = CIRNetwork(cfg)
    path = tmp_path / "small.pt"
    save(net, path, step=7)
    back = load_network(path)
    assert back.config == cfg
    for (k, a), (k2, b) in zip(net.state_dict().items(), back.state_dict().items()):
        assert k == k2 and torch.equal(a, b)
    assert torch.load(path, weights_only=True)["meta"] == {"step": 7}


def _saved_and_fresh(source_config, target_config, path):
    """A network of source_config saved at path, and a freshly initialised one of target_config."""
    torch.manual_seed(0)
    source = CIRNetwork(source_config)
    save(source, path)
    torch.manual_seed(1)
    return source, CIRNetwork(target_config)


def test_warm_start_rgb_from_rgbd_starts_by_ignoring_the_depth_planes(tmp_path):
    path = tmp_path / "rgbd.pt"
    rgbd, rgb = _saved_and_fresh(NetworkConfig.small(), NetworkConfig.small(rgb_only=True), path)
    fresh = {k: v.clone() for k, v in rgb.state_dict().items()}
    report = warm_start(rgb, path)
    assert report["ignored"] == [] and len(report["widened"]) == 1
    assert report["kept"] and all(k.startswith("agg.") for k in report["kept"])
    after, source = rgb.state_dict(), rgbd.state_dict()
    for k in report["copied"]:
        assert torch.equal(after[k], source[k]), k
    for k in report["kept"]:
        assert torch.equal(after[k], fresh[k]), k
    # the widened layer: on (correlation planes, depth planes) it gives the RGB-D layer's output
    name = report["widened"][0]
    layer_rgb = dict(rgb.named_modules())[name.rsplit(".", 1)[0]]
    layer_rgbd = dict(rgbd.named_modules())[name.rsplit(".", 1)[0]]
    corr = torch.randn(2, rgbd.config.corr_planes, 5, 6)
    depth_planes = torch.randn(2, rgb.config.corr_planes - rgbd.config.corr_planes, 5, 6)
    with torch.no_grad():
        torch.testing.assert_close(layer_rgb(torch.cat([corr, depth_planes], 1)), layer_rgbd(corr))


def test_warm_start_names_what_does_not_fit(tmp_path):
    path = tmp_path / "small.pt"
    save(CIRNetwork(NetworkConfig.small()), path)
    paper = CIRNetwork(NetworkConfig.paper())
    before = {k: v.clone() for k, v in paper.state_dict().items()}
    with pytest.raises(ValueError, match=r"warm_start: the weights do not fit .*fnet\.conv1\.weight: file"):
        warm_start(paper, path)
    assert all(torch.equal(v, before[k]) for k, v in paper.state_dict().items())  # nothing half-copied
    with pytest.raises(ValueError, match="no entry of the file matches"):
        warm_start(CIRNetwork(NetworkConfig.small()), {"other.weight": torch.zeros(2)})


def test_warm_start_modules_gives_a_tiny_network_a_small_ones_encoders(tmp_path):
    from cir.model import get_config

    path = tmp_path / "small.pt"
    small, tiny = _saved_and_fresh(NetworkConfig.small(), get_config("tiny"), path)
    assert tiny.config.feature_dim == small.config.feature_dim and tiny.config.hidden_dim < small.config.hidden_dim
    fresh = {k: v.clone() for k, v in tiny.state_dict().items()}
    with pytest.raises(ValueError, match=r"do not fit .*cnet\.conv2\.weight"):  # without modules: an error
        warm_start(tiny, path)
    with pytest.raises(ValueError, match=r"modules must name some of the network's modules .*'nope'"):
        warm_start(tiny, path, modules=["fnet", "nope"])
    assert all(torch.equal(v, fresh[k]) for k, v in tiny.state_dict().items())
    report = warm_start(tiny, path, modules=("fnet", "cnet"))
    after, source = tiny.state_dict(), small.state_dict()
    assert report["reshaped"] == ["cnet.conv2.weight", "cnet.conv2.bias"]
    assert set(report["copied"]) == {k for k in after if k.split(".")[0] in ("fnet", "cnet")} - set(report["reshaped"])
    assert report["kept"] and all(k.startswith("update.") for k in report["kept"]) and not report["widened"]
    for k in report["copied"]:
        assert torch.equal(after[k], source[k]), k
    for k in report["kept"] + report["reshaped"]:
        assert torch.equal(after[k], fresh[k]), k
    # the same features: the correlation volume a tiny network starts from is the small one's
    x = torch.rand(1, 2, 3, 32, 48)
    with torch.no_grad():
        torch.testing.assert_close(tiny.features(x), small.features(x))


def test_conventions_are_saved_with_the_network(tmp_path):
    from cir.model.checkpoint import save

    for conv in ("cir", "authors"):
        net = CIRNetwork(NetworkConfig.small(rgb_only=False).__class__.from_dict(
            {**NetworkConfig.small().to_dict(), "conventions": conv}))
        save(net, tmp_path / f"{conv}.pt")
        assert load_network(tmp_path / f"{conv}.pt").config.conventions == conv
    # a cir file saved before the field existed keeps cir's conventions
    payload = torch.load(tmp_path / "cir.pt", weights_only=True)
    del payload["config"]["conventions"]
    torch.save(payload, tmp_path / "old.pt")
    assert load_network(tmp_path / "old.pt").config.conventions == "cir"
    with pytest.raises(ValueError, match="conventions"):
        NetworkConfig(conventions="theirs")
