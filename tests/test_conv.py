"""cir.model.conv: NNPACK's Winograd convolutions at inference, the direct convolution everywhere else."""
import pytest
import torch
import torch.nn.functional as F

from cir.model import conv as conv_mod
from cir.model.conv import Conv2d, conv2d, winograd, winograd_available

needs_nnpack = pytest.mark.skipif(not winograd_available(), reason="this torch build has no NNPACK")


@pytest.fixture
def nnpack_calls(monkeypatch):
    """Counts the calls that reach NNPACK."""
    calls = []
    real = torch._nnpack_spatial_convolution

    def counted(*args, **kwargs):
        calls.append(args[0].shape)
        return real(*args, **kwargs)

    monkeypatch.setattr(torch, "_nnpack_spatial_convolution", counted)
    return calls


def _inputs(c=32, k=24, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(3, c, 13, 17, generator=g, dtype=dtype)
    w = torch.randn(k, c, 3, 3, generator=g, dtype=dtype) / (3 * c**0.5)
    b = torch.randn(k, generator=g, dtype=dtype)
    return x, w, b


@needs_nnpack
def test_winograd_matches_the_direct_convolution(nnpack_calls):
    x, w, b = _inputs()
    ref = F.conv2d(x.double(), w.double(), b.double(), padding=1)
    with torch.no_grad(), winograd() as on:
        y = conv2d(x, w, b, padding=1)
        y_nobias = conv2d(x, w, None, padding=1)
    assert on and len(nnpack_calls) == 2
    assert y.shape == ref.shape and y.is_contiguous()
    scale = ref.abs().max()
    assert (y.double() - ref).abs().max() < 1e-4 * scale
    assert (y_nobias.double() - (ref - b.double().view(1, -1, 1, 1))).abs().max() < 1e-4 * scale
    # a different function in rounding only: it is not the direct convolution's float32 result bit for bit
    assert not torch.equal(y, F.conv2d(x, w, b, padding=1))


@needs_nnpack
def test_module_uses_winograd_only_inside_the_block(nnpack_calls):
    m = Conv2d(32, 24, 3, padding=1)
    x = torch.randn(2, 32, 9, 11)
    with torch.no_grad():
        direct = m(x)
        assert nnpack_calls == []
        with winograd():
            fast = m(x)
        assert len(nnpack_calls) == 1
        with winograd(False):
            assert torch.equal(m(x), direct)
    assert len(nnpack_calls) == 1
    assert torch.allclose(fast, direct, rtol=1e-4, atol=1e-4)
    assert set(m.state_dict()) == {"weight", "bias"}  # an nn.Conv2d's keys: checkpoints load unchanged


@needs_nnpack
@pytest.mark.parametrize(
    "case",
    ["grad", "channels_last", "stride", "kernel5", "few_outputs", "float64", "dilation", "groups", "padding0", "empty"],
)
def test_ineligible_convolutions_are_the_direct_one_bit_for_bit(case, nnpack_calls):
    x, w, b = _inputs(dtype=torch.float64 if case == "float64" else torch.float32)
    kw = dict(stride=1, padding=1, dilation=1, groups=1)
    if case == "channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
    elif case == "stride":
        kw["stride"] = 2
    elif case == "kernel5":
        w = torch.randn(24, 32, 5, 5)
        kw["padding"] = 2
    elif case == "few_outputs":
        w, b = w[:3], b[:3]
    elif case == "dilation":
        kw.update(dilation=2, padding=2)
    elif case == "groups":
        w = w[:, :16].contiguous()
        kw["groups"] = 2
    elif case == "padding0":
        kw["padding"] = 0
    elif case == "empty":
        x = x[:0]
    if case == "grad":
        w = w.clone().requires_grad_(True)
        with winograd():
            y = conv2d(x, w, b, **kw)
        y.sum().backward()
        assert w.grad is not None
    else:
        with torch.no_grad(), winograd():
            y = conv2d(x, w, b, **kw)
    assert nnpack_calls == []
    assert torch.equal(y.detach(), F.conv2d(x, w.detach(), b, **kw))


@needs_nnpack
def test_another_thread_count_or_process_falls_back(monkeypatch, nnpack_calls):
    x, w, b = _inputs()
    with torch.no_grad(), winograd():
        conv2d(x, w, b, padding=1)  # fixes the pool of this process, if no earlier call did
        first = len(nnpack_calls)
        pid, threads = conv_mod._POOL
        real = torch.get_num_threads
        monkeypatch.setattr(torch, "get_num_threads", lambda: threads + 1)
        assert torch.equal(conv2d(x, w, b, padding=1), F.conv2d(x, w, b, padding=1))
        monkeypatch.setattr(torch, "get_num_threads", real)
        monkeypatch.setattr(conv_mod.os, "getpid", lambda: pid + 1)  # as in a child forked after the pool started
        assert torch.equal(conv2d(x, w, b, padding=1), F.conv2d(x, w, b, padding=1))
    assert first >= 1 and len(nnpack_calls) == first


def test_winograd_rejects_a_non_bool():
    with pytest.raises(TypeError, match="enabled must be a bool"):
        with winograd(1):
            pass


def test_without_nnpack_the_block_is_off(monkeypatch):
    monkeypatch.setattr(conv_mod, "winograd_available", lambda: False)
    x, w, b = _inputs()
    with torch.no_grad(), winograd() as on:
        assert not on
        assert torch.equal(conv2d(x, w, b, padding=1), F.conv2d(x, w, b, padding=1))


def _float32_estimator(**kw):
    import dataclasses

    from _model_scene import TINY
    from cir.model import CIRNetwork, NetworkEstimator

    # wide enough that the GRU's and the heads' 3x3 convolutions have MIN_OUT_CHANNELS outputs
    cfg = dataclasses.replace(TINY, feature_dim=16, hidden_dim=16, context_dim=16, corr_hidden=16, motion_hidden=16,
                              motion_dim=16, head_dim=16)
    torch.manual_seed(0)
    return NetworkEstimator(CIRNetwork(cfg).eval(), backend="torch", **kw)


def _run(est, steps=2):
    from _model_scene import scene

    pairs, G, r2i, i2r = scene(dtype=torch.float32)
    state = est.begin(pairs)
    return [est.revise(state, G, r2i, i2r) for _ in range(steps)]


@needs_nnpack
def test_estimator_runs_winograd_at_float32_inference_only(nnpack_calls):
    with torch.no_grad():
        fast = _run(_float32_estimator())
    assert len(nnpack_calls) > 0  # the default at CPU inference
    n = len(nnpack_calls)
    with torch.no_grad():
        direct = _run(_float32_estimator(winograd=False))
    assert len(nnpack_calls) == n
    for a, b in zip(fast, direct):
        for name in ("tgt_r2i", "w_r2i", "tgt_i2r", "w_i2r"):
            torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=1e-3, atol=1e-4)
    train = _float32_estimator()
    train.network.train()
    _run(train)  # training with gradients recorded: the direct convolution, as the gradient tests see it
    assert len(nnpack_calls) == n


def test_estimator_rejects_a_bad_winograd_setting():
    from cir.model import CIRNetwork, NetworkConfig, NetworkEstimator

    with pytest.raises(ValueError, match="winograd must be None, True or False"):
        NetworkEstimator(CIRNetwork(NetworkConfig.small()), winograd="yes")


@needs_nnpack
def test_estimator_goes_back_to_channels_last_when_the_thread_count_changed(monkeypatch):
    est = _float32_estimator()
    with torch.no_grad():
        _run(est, steps=1)  # starts the pool, if no earlier test did
        assert est._winograd() and est._layout(torch.device("cpu")) == torch.contiguous_format
        threads = conv_mod._POOL[1]
        monkeypatch.setattr(torch, "get_num_threads", lambda: threads + 1)
        assert not conv_mod.winograd_usable()
        assert not est._winograd() and est._layout(torch.device("cpu")) == torch.channels_last


# ------------------------------------------------------------------ reduced precision (bfloat16)

def _bf16_reference(x, w, b, **kw):
    """The convolution of the bfloat16-rounded operands, in float64, rounded to bfloat16 at the end."""
    r = lambda t: None if t is None else t.to(torch.bfloat16).double()  # noqa: E731
    return F.conv2d(r(x), r(w), r(b), **kw).to(torch.bfloat16).double()


@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_reduced_precision_is_the_bfloat16_convolution(layout, nnpack_calls):
    x, w, b = _inputs()
    if layout == "channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
    ref = _bf16_reference(x, w, b, padding=1)
    with torch.no_grad(), winograd(), conv_mod.reduced_precision("bfloat16") as dtype:
        y = conv2d(x, w, b, padding=1)
        y1 = Conv2d(32, 24, 1)
        y1.weight.data, y1.bias.data = w[:, :, 1:2, 1:2].contiguous(), b
        one = y1(x)
    assert dtype == torch.bfloat16 and nnpack_calls == []  # it takes precedence over NNPACK
    assert y.dtype == torch.float32 and y.shape == ref.shape
    scale = ref.abs().max()
    # float32 accumulation: the bfloat16 output rounding (2^-8 relative) bounds the difference
    assert (y.double() - ref).abs().max() <= 2**-7 * scale
    assert (one.double() - _bf16_reference(x, w[:, :, 1:2, 1:2], b)).abs().max() <= 2**-7 * scale
    # it is not the float32 convolution: the operands were rounded to 8 significant bits
    direct = F.conv2d(x.double(), w.double(), b.double(), padding=1)
    assert (y.double() - direct).abs().max() > 1e-5 * scale


@pytest.mark.parametrize("case", ["grad", "float64", "float32_mode", "outside"])
def test_reduced_precision_leaves_other_convolutions_alone(case):
    x, w, b = _inputs(dtype=torch.float64 if case == "float64" else torch.float32)
    precision = "float32" if case == "float32_mode" else "bfloat16"
    if case == "grad":
        w = w.clone().requires_grad_(True)
        with conv_mod.reduced_precision(precision):
            y = conv2d(x, w, b, padding=1)
        y.sum().backward()
        assert w.grad is not None and w.grad.dtype == torch.float32
    elif case == "outside":
        with conv_mod.reduced_precision(precision):
            pass
        with torch.no_grad():
            y = conv2d(x, w, b, padding=1)
    else:
        with torch.no_grad(), conv_mod.reduced_precision(precision):
            y = conv2d(x, w, b, padding=1)
    assert torch.equal(y.detach(), F.conv2d(x, w.detach(), b, padding=1))


def test_reduced_precision_rejects_an_unknown_precision():
    with pytest.raises(ValueError, match="precision must be one of"):
        with conv_mod.reduced_precision("float16"):
            pass
    from cir.model import CIRNetwork, NetworkConfig, NetworkEstimator

    with pytest.raises(ValueError, match="precision must be one of"):
        NetworkEstimator(CIRNetwork(NetworkConfig.small()), precision="half")


def test_estimator_runs_bfloat16_at_inference_only(monkeypatch, nnpack_calls):
    seen = []
    real = F.conv2d

    def spy(x, w, *a, **k):
        seen.append(x.dtype)
        return real(x, w, *a, **k)

    monkeypatch.setattr(conv_mod.F, "conv2d", spy)
    with torch.no_grad():
        low = _run(_float32_estimator(precision="bfloat16"))
    assert seen and set(seen) == {torch.bfloat16} and nnpack_calls == []  # every convolution, none through NNPACK
    seen.clear()
    with torch.no_grad():
        full = _run(_float32_estimator(winograd=False))
    assert set(seen) == {torch.float32}
    for a, b in zip(low, full):
        for name in ("tgt_r2i", "w_r2i", "tgt_i2r", "w_i2r"):
            assert getattr(a, name).dtype == getattr(b, name).dtype
            torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0.05, atol=0.05)
    seen.clear()
    train = _float32_estimator(precision="bfloat16")
    train.network.train()
    _run(train)  # gradients recorded: the network's own dtype
    assert set(seen) == {torch.float32}


def test_mixed_precision_keeps_the_feature_encoder_in_float32(monkeypatch, nnpack_calls):
    est = _float32_estimator(precision="mixed")
    inside = []  # whether the feature encoder is running
    est.network.fnet.register_forward_pre_hook(lambda *_: inside.append(True))
    est.network.fnet.register_forward_hook(lambda *_: inside.append(False))
    seen = {True: set(), False: set()}
    real = F.conv2d

    def spy(x, w, *a, **k):
        seen[bool(inside and inside[-1])].add(x.dtype)
        return real(x, w, *a, **k)

    monkeypatch.setattr(conv_mod.F, "conv2d", spy)
    with torch.no_grad():
        _run(est)
    assert seen[True] == {torch.float32}  # the correlation features
    assert seen[False] == {torch.bfloat16} and nnpack_calls == []  # context encoder, update block, heads


def test_bfloat16_native_reads_the_cpu_flags(monkeypatch):
    assert conv_mod.bfloat16_native() in (True, False)
    monkeypatch.setattr(conv_mod, "_cpu_has", lambda flag: flag == "amx_bf16")
    assert conv_mod.bfloat16_native()
    monkeypatch.setattr(conv_mod, "_cpu_has", lambda flag: False)
    assert not conv_mod.bfloat16_native()


@pytest.mark.parametrize("native", [True, False])
def test_auto_precision_is_bfloat16_where_the_cpu_has_it(monkeypatch, native):
    from cir.model import estimator as est_mod

    monkeypatch.setattr(est_mod, "bfloat16_native", lambda: native)
    est = _float32_estimator(precision="auto")
    with torch.no_grad():
        assert est._precision() == ("mixed" if native else "float32")
        assert est._winograd() == (not native and conv_mod.winograd_usable())
    est.network.train()
    assert est._precision() == "float32"  # gradients recorded: never reduced
    est.precision = "double"
    with torch.no_grad(), pytest.raises(ValueError, match="precision must be one of"):
        est._precision()


def test_the_estimator_keeps_objects_in_one_thread_where_nnpack_runs():
    """NNPACK's one thread pool would serialise side-by-side objects: thread_safe says no there."""
    from cir.model import CIRNetwork, NetworkConfig, NetworkEstimator

    est = NetworkEstimator(CIRNetwork(NetworkConfig.small()).eval(), precision="float32")
    est.winograd = True
    assert not est.thread_safe
    est.winograd = False
    assert est.thread_safe
    est.winograd = None  # auto: NNPACK at float32 CPU inference where torch has it
    assert est.thread_safe == (not winograd_available())
    est.precision = "mixed"
    assert est.thread_safe
