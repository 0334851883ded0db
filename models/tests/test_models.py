"""Models: shapes, one SGD step, ONNX parity (batch 1 and 7), masking, config errors, frozen backbones, cache."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from torch import nn

from temu_models.config import ConfigError, ModelConfig
from temu_models.encoders import FeatureCache, FrameEncoder, FrozenBackbone, ResNet50
from temu_models.models import LOG_SCALE, ExportWrapper, SlipModel, build_model, lift_step, signed_log, tared

torch.set_num_threads(1)

T = 4
SHAPES = {"tactile": [T, 6, 16, 16], "rgb": [T, 3, 12, 16], "ft": [T, 5, 6], "proprio": [T, 15]}
ALL = ["tactile", "rgb", "ft", "proprio"]
TINY = dict(embed_dim=8, mlp_hidden=8, dropout=0.1, rnn_hidden=6, rnn_layers=2, rnn_dropout=0.1, d_model=8, heads=2,
            layers=1, ff_dim=16, bottleneck_tokens=2, bottleneck_layers=2, aux_weight=0.25)

VARIANTS = {
    "pool_mlp_tactile": dict(kind="pool_mlp", modalities=["tactile"]),
    "pool_mlp_ft": dict(kind="pool_mlp", modalities=["ft"]),
    "rnn_lstm_bi": dict(kind="rnn_fusion", rnn="lstm", bidirectional=True),
    "rnn_lstm_uni": dict(kind="rnn_fusion", rnn="lstm", bidirectional=False),
    "rnn_gru_bi": dict(kind="rnn_fusion", rnn="gru", bidirectional=True),
    "rnn_gru_uni": dict(kind="rnn_fusion", rnn="gru", bidirectional=False, rnn_layers=1),
    "rnn_lstm_projections": dict(kind="rnn_fusion", projections={"tactile": 5, "rgb": 5, "ft": 3, "proprio": 2}),
    "transformer": dict(kind="transformer"),
    "bottleneck": dict(kind="bottleneck"),
    "bottleneck_motion": dict(kind="bottleneck", motion=["tactile", "rgb"]),
    "bottleneck_tare": dict(kind="bottleneck", tare=["ft", "proprio"]),
    "rnn_lstm_tare": dict(kind="rnn_fusion", tare=["ft"]),
    "bottleneck_log_tare": dict(kind="bottleneck", tare=["ft"], log_inputs=["ft", "proprio"]),
    "rnn_lstm_log": dict(kind="rnn_fusion", log_inputs=["ft"]),
    "bottleneck_lift": dict(kind="bottleneck", lift=True),
    "transformer_lift_tare": dict(kind="transformer", lift=True, tare=["ft"]),
    "rnn_lstm_lift_log": dict(kind="rnn_fusion", lift=True, log_inputs=["ft"]),
    "bottleneck_lift_margin": dict(kind="bottleneck", lift=True, margin=True),
    "rnn_lstm_lift_margin_tare": dict(kind="rnn_fusion", lift=True, margin=True, tare=["proprio"]),
}
TIMESTEP_NS = 1_000_000_000  # the default spec's: `model.lift` reads the lift 2 timesteps after the closing
# A normalisation like a spec's (per-channel means and positive stds), for `log_inputs`.
NORM = {"ft_mean": [0.4, -0.2, 9.0, 0.01, -0.02, 0.0], "ft_std": [0.5, 0.5, 3.0, 0.02, 0.02, 0.01],
        "proprio_mean": [0.1 * i for i in range(12)] + [0.04, 12.0, 14.0],
        "proprio_std": [0.5] * 12 + [0.02, 6.0, 6.0]}


def tiny_cfg(**kw) -> ModelConfig:
    d = dict(TINY, modalities=list(ALL))
    d.update(kw)
    return ModelConfig(**d)


def make_model(name: str) -> SlipModel:
    torch.manual_seed(0)
    return build_model(tiny_cfg(**VARIANTS[name]), SHAPES, normalization=NORM, timestep_ns=TIMESTEP_NS)


def batch(model: SlipModel, B: int, seed: int = 1, partial_masks: bool = True):
    g = torch.Generator().manual_seed(seed)
    inputs = {m: torch.rand(B, *SHAPES[m], generator=g) for m in model.modalities}
    masks = {}
    for i, m in enumerate(model.modalities):
        k = (torch.rand(B, T, generator=g) > 0.3).float() if partial_masks else torch.ones(B, T)
        if partial_masks and B > 1:
            k[(i + 1) % B] = 0.0  # one row with this modality fully masked
        masks[m] = k
    for m in model.modalities:
        inputs[m] = inputs[m] * masks[m].view(B, T, *([1] * (inputs[m].dim() - 2)))  # masked timesteps are zeros
    return inputs, masks


def labels(B: int) -> torch.Tensor:
    return (torch.arange(B) % 2).float()


def total_loss(model: SlipModel, inputs, masks, y, probe_weight: float = 0.25) -> torch.Tensor:
    logit, probes = model(inputs, masks)
    bce = nn.functional.binary_cross_entropy_with_logits
    return bce(logit, y) + probe_weight * bce(probes, y[:, None].expand_as(probes))


@pytest.mark.parametrize("name", list(VARIANTS))
def test_forward_shapes(name):
    model = make_model(name)
    assert model.modalities == [m for m in ALL if m in model.cfg.modalities]
    for B in (1, 3):
        for train in (True, False):
            model.train(train)
            logit, probes = model(*batch(model, B))
            assert logit.shape == (B,) and logit.dtype == torch.float32
            assert probes.shape == (B, len(model.modalities))
            assert torch.isfinite(logit).all() and torch.isfinite(probes).all()


@pytest.mark.parametrize("name", list(VARIANTS))
def test_sgd_step_lowers_loss_and_reaches_every_parameter(name):
    model = make_model(name)
    inputs, masks = batch(model, 6)
    y = labels(6)
    model.train()
    total_loss(model, inputs, masks, y).backward()
    for n, p in model.named_parameters():
        if p.requires_grad:
            assert p.grad is not None, f"{n} gets no gradient"
            assert torch.isfinite(p.grad).all(), n
    model.zero_grad()
    model.eval()  # deterministic: the same function before and after the step
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.05)
    before = total_loss(model, inputs, masks, y)
    before.backward()
    opt.step()
    with torch.no_grad():
        after = total_loss(model, inputs, masks, y)
    assert after.item() < before.item(), (before.item(), after.item())


@pytest.mark.parametrize("name", list(VARIANTS))
def test_fully_masked_modality_is_finite(name):
    model = make_model(name)
    for dead in model.modalities:
        inputs, masks = batch(model, 3, partial_masks=False)
        masks[dead] = torch.zeros(3, T)
        inputs[dead] = torch.zeros_like(inputs[dead])
        model.train()
        loss = total_loss(model, inputs, masks, labels(3))
        assert torch.isfinite(loss)
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
        model.zero_grad()
        model.eval()
        with torch.no_grad():
            logit, probes = model(inputs, masks)
        assert torch.isfinite(logit).all() and torch.isfinite(probes).all()
    # Every modality dead at once: still finite.
    inputs, masks = batch(model, 2, partial_masks=False)
    masks = {m: torch.zeros(2, T) for m in masks}
    with torch.no_grad():
        logit, probes = model.eval()({m: torch.zeros_like(x) for m, x in inputs.items()}, masks)
    assert torch.isfinite(logit).all() and torch.isfinite(probes).all()


@pytest.mark.parametrize("name", list(VARIANTS))
def test_masked_timesteps_are_ignored(name):
    model = make_model(name).eval()
    inputs, masks = batch(model, 4)
    noisy = {m: torch.where(masks[m].view(4, T, *([1] * (x.dim() - 2))) > 0, x, torch.randn_like(x) * 5) for m, x in inputs.items()}
    with torch.no_grad():
        a, pa = model(inputs, masks)
        b, pb = model(noisy, masks)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-5)


def export_onnx(model: SlipModel, path) -> list[str]:
    """Exports `model` (eval) with a dynamic batch axis the way serving does; returns the input names."""
    torch.backends.mha.set_fastpath_enabled(False)
    wrapper = ExportWrapper(model.eval())
    inputs, masks = batch(model, 3)
    args = tuple(t for m in model.modalities for t in (inputs[m], masks[m]))
    b = torch.export.Dim("batch", min=1, max=4096)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(wrapper, args, str(path), dynamo=True, opset_version=20,
                          dynamic_shapes=(tuple({0: b} for _ in args),), input_names=wrapper.input_names(),
                          output_names=["slip_logit", "probe_logits"], verbose=False)
    return wrapper.input_names()


def assert_onnx_parity(model: SlipModel, path, batches=(1, 7), tol=1e-4):
    import onnxruntime as ort

    names = export_onnx(model, path)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == names
    for B in batches:
        inputs, masks = batch(model, B, seed=10 + B)
        with torch.no_grad():
            ref = [t.numpy() for t in model(inputs, masks)]
        feed = {}
        for m in model.modalities:
            feed[m], feed[f"{m}_mask"] = inputs[m].numpy(), masks[m].numpy()
        out = sess.run(["slip_logit", "probe_logits"], feed)
        for r, o in zip(ref, out):
            assert o.shape == r.shape
            np.testing.assert_allclose(o, r, rtol=tol, atol=tol)


@pytest.mark.parametrize("name", list(VARIANTS))
def test_onnx_parity(name, tmp_path):
    assert_onnx_parity(make_model(name), tmp_path / f"{name}.onnx")


def test_modalities_follow_input_order():
    model = build_model(tiny_cfg(kind="transformer", modalities=["proprio", "ft", "tactile"]), SHAPES)
    assert model.modalities == ["tactile", "ft", "proprio"]


def test_aux_weight():
    assert make_model("bottleneck").aux_weight() == 0.25
    for name in ("pool_mlp_tactile", "rnn_lstm_bi", "transformer"):
        m = make_model(name)
        assert m.aux_weight() == 0.0
        assert m.aux_weight(ogm=True) == 0.25


@pytest.mark.parametrize("name", ["rnn_lstm_projections", "transformer", "bottleneck"])
def test_branch_parameters_are_disjoint(name):
    model = make_model(name)
    seen: set[int] = set()
    for m in model.modalities:
        ids = {id(p) for p in model.branch_parameters(m)}
        assert ids and not ids & seen, m
        seen |= ids


def test_motion_needs_an_image_modality_of_the_model_and_the_cnn():
    for motion, why in ((["ft"], "image"), (["side_cam"], "image"), (["tactile"], None)):
        cfg = tiny_cfg(kind="bottleneck", motion=motion)
        if why is None:
            cfg.validate()
        else:
            with pytest.raises(ConfigError, match="model.motion"):
                cfg.validate()
    # The motion channels are the frame-to-frame differences: a still clip and a moving one differ, two still clips
    # at different frames do not differ more than the frames do.
    model = build_model(tiny_cfg(kind="bottleneck", motion=["tactile"], modalities=["tactile"]), SHAPES).eval()
    x = torch.rand(1, *SHAPES["tactile"])
    still = x[:, :1].expand_as(x).clone()
    mask = torch.ones(1, T)
    with torch.no_grad():
        e_still = model.encode("tactile", still, mask)
        e_move = model.encode("tactile", x, mask)
        plain = build_model(tiny_cfg(kind="bottleneck", modalities=["tactile"]), SHAPES).eval()
    assert model.encoders["tactile"].features[0].in_channels == 2 * SHAPES["tactile"][1]
    assert plain.encoders["tactile"].features[0].in_channels == SHAPES["tactile"][1]
    assert torch.allclose(e_still[0, 0], e_still[0, 1]) and not torch.allclose(e_move[0, 1], e_still[0, 1])


@pytest.mark.parametrize("field", ["tare", "log_inputs"])
def test_tare_and_log_inputs_take_the_models_series_modalities_once(field):
    for listed, ok in ((["tactile"], False), (["rgb"], False), (["ft", "ft"], False), (["proprio"], True),
                       (["ft", "proprio"], True)):
        cfg = tiny_cfg(kind="bottleneck", **{field: listed})
        if ok:
            cfg.validate()
        else:
            with pytest.raises(ConfigError, match=f"model.{field}"):
                cfg.validate()
    with pytest.raises(ConfigError, match=f"model.{field}: 'ft' is not one of the model's"):
        tiny_cfg(kind="bottleneck", modalities=["tactile"], **{field: ["ft"]}).validate()


def test_tare_is_the_difference_to_the_first_present_timestep():
    # By hand: timestep 0 masked, so timestep 1 is the reference (ft: the mean of its readings); masked steps stay 0.
    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, T, 5, 6, generator=g)
    mask = torch.tensor([[0.0, 1.0, 0.0, 1.0], [1.0, 1.0, 1.0, 1.0]])
    x = x * mask.view(2, T, 1, 1)
    d = tared(x, mask)
    assert torch.allclose(d[0, 3], x[0, 3] - x[0, 1].mean(dim=0))
    assert torch.allclose(d[1, 2], x[1, 2] - x[1, 0].mean(dim=0))
    assert torch.count_nonzero(d[0, 0]) == 0 and torch.count_nonzero(d[0, 2]) == 0
    assert torch.count_nonzero(tared(x, torch.zeros(2, T))) == 0
    p = torch.rand(2, T, 15, generator=g)
    assert torch.allclose(tared(p, None)[:, 2], p[:, 2] - p[:, 0])
    # What the tare is for: a per-window bias (the F/T sensor's, the object's weight before the lift) shifts the raw
    # channels but not the tared ones, so the encoder sees a step whatever the bias.
    model = build_model(tiny_cfg(kind="bottleneck", modalities=["ft"], tare=["ft"]), SHAPES).eval()
    assert model.encoders["ft"].net[0].in_channels == 12
    bias = torch.tensor([0.7, -0.3, 1.1, 0.05, 0.0, -0.2]) * mask.view(2, T, 1, 1)
    assert torch.allclose(tared(x + bias, mask), tared(x, mask), atol=1e-6)
    with torch.no_grad():
        assert not torch.allclose(model.encode("ft", x + bias, mask), model.encode("ft", x, mask))
    plain = build_model(tiny_cfg(kind="bottleneck", modalities=["proprio"]), SHAPES)
    tare = build_model(tiny_cfg(kind="bottleneck", modalities=["proprio"], tare=["proprio"]), SHAPES)
    assert tare.encoders["proprio"].net[0].in_features == 2 * plain.encoders["proprio"].net[0].in_features == 30


def test_log_inputs_are_the_raw_readings_on_a_signed_log_scale_and_need_the_normalisation():
    cfg = tiny_cfg(kind="bottleneck", modalities=["ft", "proprio"], tare=["ft"], log_inputs=["ft", "proprio"])
    with pytest.raises(ConfigError, match="normalisation"):
        build_model(cfg, SHAPES)
    with pytest.raises(ConfigError, match="proprio"):
        build_model(cfg, SHAPES, normalization={**NORM, "proprio_std": [0.0] * 15})
    with pytest.raises(ConfigError, match="ft_mean"):
        build_model(cfg, SHAPES, normalization={k: v for k, v in NORM.items() if k != "ft_mean"})
    model = build_model(cfg, SHAPES, normalization=NORM).eval()
    assert model.encoders["ft"].net[0].in_channels == 4 * 6 and model.encoders["proprio"].net[0].in_features == 30
    # By hand: the encoder of proprio sees [z, signed_log(raw / std)] with raw = z·std + mean, zero where masked.
    seen = {}
    model.encoders["proprio"].register_forward_hook(lambda mod, args, out: seen.__setitem__("proprio", args[0]))
    model.encoders["ft"].register_forward_hook(lambda mod, args, out: seen.__setitem__("ft", args[0]))
    g = torch.Generator().manual_seed(5)
    mean, std = torch.tensor(NORM["proprio_mean"]), torch.tensor(NORM["proprio_std"])
    raw = mean + std * torch.randn(2, T, 15, generator=g)
    mask = torch.tensor([[1.0, 1.0, 0.0, 1.0], [1.0, 1.0, 1.0, 1.0]])
    z = (raw - mean) / std * mask.unsqueeze(-1)
    with torch.no_grad():
        model.encode("proprio", z, mask)
    got = seen["proprio"].reshape(2, T, 30)
    assert torch.allclose(got[..., :15], z)
    assert torch.allclose(got[1, :, 15:], torch.sign(raw[1]) * torch.log1p(torch.abs(raw[1] / std) / LOG_SCALE), atol=1e-5)
    assert torch.count_nonzero(got[0, 2]) == 0
    # What the scale is for: well above LOG_SCALE stds it is log|raw| + a constant per channel, so a ratio of two
    # readings (grip force against weight) is a difference the first linear layer can form, at any magnitude.
    a, b = torch.tensor([20.0, 200.0]), torch.tensor([10.0, 100.0])
    assert torch.allclose(signed_log(a) - signed_log(b), torch.full((2,), np.log(2.0)), atol=0.01)
    assert torch.allclose(signed_log(-a), -signed_log(a)) and signed_log(torch.zeros(1)).item() == 0.0
    # ft tared and logged: [z, Δz, signed_log(raw / std), signed_log(Δz)] — the tared difference is in stds already.
    f_mean, f_std = torch.tensor(NORM["ft_mean"]), torch.tensor(NORM["ft_std"])
    f_raw = f_mean + f_std * torch.randn(2, T, 5, 6, generator=g)
    fz = (f_raw - f_mean) / f_std
    with torch.no_grad():
        model.encode("ft", fz, None)
    got = seen["ft"].reshape(2, T, 5, 24)
    step = fz - fz[:, :1].mean(dim=2, keepdim=True)
    assert torch.allclose(got[..., 6:12], step, atol=1e-5)
    assert torch.allclose(got[..., 12:18], signed_log(f_raw / f_std), atol=1e-4)
    assert torch.allclose(got[..., 18:], signed_log(step), atol=1e-4)
    # The statistics travel in the state dict (a checkpoint rebuilt on another dataset's spec gets the trained ones).
    sd = model.state_dict()
    assert torch.allclose(sd["log_offset_proprio"], mean / std)
    other = build_model(cfg, SHAPES, normalization={**NORM, "proprio_mean": [0.0] * 15})
    other.load_state_dict(sd)
    assert torch.allclose(other.log_offset_proprio, mean / std)


def test_the_lift_is_the_probes_lift_step_in_the_graph_and_reaches_every_ft_reading():
    from pathlib import Path as _Path

    from temu_models import probe
    from temu_models.data import Dataset

    cfg = tiny_cfg(kind="bottleneck", modalities=["ft", "proprio"], lift=True)
    model = build_model(cfg, SHAPES, normalization=NORM, timestep_ns=TIMESTEP_NS).eval()
    assert model.encoders["ft"].net[0].in_channels == 6 + 3 and model.lift_delay == 2
    # Windows in newtons: the gripper closes at `closing` (grip force 20 N from there), the object weighs on the
    # sensor's z from two seconds later; a gap, a window that ends early, a gripper that never closes, no F/T.
    n = 6
    g = torch.Generator().manual_seed(7)
    f_mean, f_std = torch.tensor(NORM["ft_mean"]), torch.tensor(NORM["ft_std"])
    p_mean, p_std = torch.tensor(NORM["proprio_mean"]), torch.tensor(NORM["proprio_std"])
    f_raw = f_mean + f_std * torch.randn(n, T, 5, 6, generator=g)
    p_raw = p_mean + p_std * torch.randn(n, T, 15, generator=g)
    closing = [0, 1, 0, 2, 1, 0]
    p_raw[..., 13] = 0.0
    for i, c in enumerate(closing):
        p_raw[i, c:, 13] = 20.0
    p_raw[2, :, 13] = 0.5  # never closed
    fm = torch.ones(n, T)
    pm = torch.ones(n, T)
    fm[1, 3] = 0.0  # a gap where the lift would be read
    fm[3, 3] = 0.0  # F/T ends one second after the closing
    fm[5] = 0.0  # no F/T at all
    pm[4, 1] = 0.0  # no proprio at the closing: the next present one
    fz = (f_raw - f_mean) / f_std * fm.view(n, T, 1, 1)
    pz = (p_raw - p_mean) / p_std * pm.view(n, T, 1)
    with torch.no_grad():
        lift = model.lift_of({"ft": fz, "proprio": pz}, {"ft": fm, "proprio": pm})
    means = f_raw[..., :3].mean(dim=2)
    want = {0: (0, 2), 1: (1, 2), 2: (0, 2), 3: (2, 2), 4: (2, 3)}
    for i, (a, b) in want.items():
        assert torch.allclose(lift[i], means[i, b] - means[i, a], atol=1e-4), (i, lift[i])
    assert torch.count_nonzero(lift[5]) == 0
    # The same numbers as the probe's numpy version on the same windows (as a dataset standardised with NORM).
    ds = Dataset(root=_Path("."), spec={"timestep_ns": TIMESTEP_NS, "normalization": NORM},
                 info={"inputs": {"ft": SHAPES["ft"], "proprio": SHAPES["proprio"]}},
                 inputs={"ft": fz.numpy(), "proprio": pz.numpy()}, masks={"ft": fm.numpy(), "proprio": pm.numpy()},
                 labels=np.zeros(n, np.float32), splits={}, meta={})
    np.testing.assert_allclose(probe.lift_step(ds)[:5], lift[:5].numpy(), atol=1e-4)
    # Every present F/T reading carries it (the encoder's input), masked timesteps zero.
    seen = {}
    model.encoders["ft"].register_forward_hook(lambda mod, args, out: seen.__setitem__("ft", args[0]))
    with torch.no_grad():
        model({"ft": fz, "proprio": pz}, {"ft": fm, "proprio": pm})
    got = seen["ft"].reshape(n, T, 5, 9)
    assert torch.allclose(got[..., :6], fz)
    assert torch.allclose(got[0, :, :, 6:], lift[0].expand(T, 5, 3))
    assert torch.count_nonzero(got[1, 3, :, 6:]) == 0
    # What it needs: ft and proprio, the normalisation, the timestep; the statistics travel in the state dict.
    with pytest.raises(ConfigError, match="model.lift: needs ft and proprio"):
        tiny_cfg(kind="bottleneck", modalities=["ft", "tactile"], lift=True).validate()
    with pytest.raises(ConfigError, match="model.lift: needs the dataset's normalisation"):
        build_model(cfg, SHAPES, timestep_ns=TIMESTEP_NS)
    with pytest.raises(ConfigError, match="timestep_ns"):
        build_model(cfg, SHAPES, normalization=NORM)
    with pytest.raises(ConfigError, match="model.lift: the normalisation of 'proprio'"):
        build_model(cfg, SHAPES, normalization={**NORM, "proprio_std": [1.0] * 14}, timestep_ns=TIMESTEP_NS)
    assert build_model(cfg, SHAPES, normalization=NORM, timestep_ns=500_000_000).lift_delay == 4
    sd = model.state_dict()
    assert torch.allclose(sd["lift_grip"], torch.tensor([12.0, 6.0])) and torch.allclose(sd["lift_ft_std"], f_std[:3])


def test_the_margin_is_each_grip_force_against_the_lift_on_every_proprio_reading():
    from pathlib import Path as _Path

    from temu_models import probe
    from temu_models.data import Dataset

    cfg = tiny_cfg(kind="bottleneck", modalities=["ft", "proprio"], lift=True, margin=True)
    model = build_model(cfg, SHAPES, normalization=NORM, timestep_ns=TIMESTEP_NS).eval()
    assert model.encoders["proprio"].net[0].in_features == 15 + 2
    # Windows in newtons: the gripper closes at timestep 1 with `force` N measured and `command` N commanded, the
    # object's weight shows on the F/T z two timesteps later: a heavy object, a light one, one whose lift reads
    # below zero (noise about a light object), a gripper that never closes (below MARGIN_FORCE_N: its lift is read
    # from the first F/T second, before the weight shows), a masked timestep.
    n = 4
    f_mean, f_std = torch.tensor(NORM["ft_mean"]), torch.tensor(NORM["ft_std"])
    p_mean, p_std = torch.tensor(NORM["proprio_mean"]), torch.tensor(NORM["proprio_std"])
    f_raw = f_mean.expand(n, T, 5, 6).clone()
    p_raw = p_mean.expand(n, T, 15).clone()
    weight = torch.tensor([2.0, 0.3, -0.2, 1.0])
    force = torch.tensor([15.0, 40.0, 15.0, 0.4])
    command = torch.tensor([15.0, 40.0, 15.0, 0.0])
    p_raw[:, 0, 13:15] = 0.0
    p_raw[:, 1:, 13] = force[:, None]
    p_raw[:, 1:, 14] = command[:, None]
    f_raw[:, 3:, :, 2] += weight[:, None, None]
    fm, pm = torch.ones(n, T), torch.ones(n, T)
    pm[1, 3] = 0.0
    fz = (f_raw - f_mean) / f_std
    pz = (p_raw - p_mean) / p_std * pm.view(n, T, 1)
    inputs, masks = {"ft": fz, "proprio": pz}, {"ft": fm, "proprio": pm}
    with torch.no_grad():
        lift = model.lift_of(inputs, masks)
        margin = model.margin_of(inputs, lift)
    assert torch.allclose(lift[:3, 2], weight[:3], atol=1e-4) and abs(float(lift[3, 2])) < 1e-4
    w = torch.log(torch.clamp(lift[:, 2], min=0.0) + 0.1)
    want_held = torch.stack([torch.log(torch.clamp(force, min=1.0)), torch.log(torch.clamp(command, min=1.0))], -1) - w[:, None]
    assert torch.allclose(margin[:, 2], want_held, atol=1e-4)
    assert torch.allclose(margin[2, 2], torch.log(torch.tensor([15.0, 15.0]) / 0.1), atol=1e-4)  # weight below 0 → 0
    assert torch.allclose(margin[0, 0], -w[0].expand(2), atol=1e-4)  # open gripper: log(MARGIN_FORCE_N) = 0
    # A heavier object at the same grip has a smaller margin; a firmer grip on the same object a larger one.
    assert margin[0, 2, 0] < margin[2, 2, 0] and margin[1, 2, 0] > torch.log(torch.tensor(15.0)) - w[1]
    # The probe's numpy version gives the same numbers on the same windows (as a dataset standardised with NORM).
    ds = Dataset(root=_Path("."), spec={"timestep_ns": TIMESTEP_NS, "normalization": NORM},
                 info={"inputs": {"ft": SHAPES["ft"], "proprio": SHAPES["proprio"]}},
                 inputs={"ft": fz.numpy(), "proprio": pz.numpy()}, masks={"ft": fm.numpy(), "proprio": pm.numpy()},
                 labels=np.zeros(n, np.float32), splits={}, meta={})
    np.testing.assert_allclose(probe.grip_margin(ds), (margin * pm.unsqueeze(-1)).numpy(), atol=1e-4)
    # Every present proprio reading carries its timestep's margin (the encoder's input), masked timesteps zero.
    seen = {}
    model.encoders["proprio"].register_forward_hook(lambda mod, args, out: seen.__setitem__("p", args[0]))
    with torch.no_grad():
        model(inputs, masks)
    got = seen["p"].reshape(n, T, 17)
    assert torch.allclose(got[..., :15], pz)
    assert torch.allclose(got[0, :, 15:], margin[0], atol=1e-5)
    assert torch.count_nonzero(got[1, 3, 15:]) == 0
    # It needs the lift; the command's statistics travel in the state dict.
    with pytest.raises(ConfigError, match="model.margin: needs model.lift"):
        tiny_cfg(kind="bottleneck", modalities=["ft", "proprio"], margin=True).validate()
    assert torch.allclose(model.state_dict()["lift_command"], torch.tensor([14.0, 6.0]))
    assert "lift_command" not in build_model(tiny_cfg(kind="bottleneck", modalities=["ft", "proprio"], lift=True),
                                             SHAPES, normalization=NORM, timestep_ns=TIMESTEP_NS).state_dict()


def test_build_model_rejects_unknown_or_absent_modality():
    with pytest.raises(ConfigError, match="sonar"):
        build_model(tiny_cfg(kind="transformer", modalities=["tactile", "sonar"]), SHAPES)
    shapes = {k: v for k, v in SHAPES.items() if k != "rgb"}
    with pytest.raises(ConfigError, match="'rgb'"):
        build_model(tiny_cfg(kind="bottleneck", modalities=["tactile", "rgb"]), shapes)
    with pytest.raises(ConfigError, match="ft"):
        build_model(tiny_cfg(kind="bottleneck", modalities=["ft"]), {"ft": [T, 30]})
    with pytest.raises(ConfigError, match="timestep"):
        build_model(tiny_cfg(kind="bottleneck", modalities=["ft", "proprio"]), {"ft": [T, 5, 6], "proprio": [T + 1, 15]})
    with pytest.raises(ConfigError, match="pool_mlp"):
        build_model(tiny_cfg(kind="pool_mlp", modalities=["ft", "proprio"]), SHAPES)


def test_pretrained_encoder_needs_its_weight_file(tmp_path):
    missing = tmp_path / "nope.pt"
    for kind in ("pool_mlp", "bottleneck"):
        with pytest.raises(ConfigError, match="nope.pt"):
            build_model(tiny_cfg(kind=kind, modalities=["tactile"], encoder="resnet50", encoder_weights=str(missing)), SHAPES)
    with pytest.raises(ConfigError, match="encoder_weights"):
        build_model(tiny_cfg(kind="pool_mlp", modalities=["rgb"], encoder="resnet50"), SHAPES)
    with pytest.raises(ConfigError, match="nope.pt"):
        FrozenBackbone("resnet50", missing)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="garbage.pt"):
        FrozenBackbone("resnet50", garbage)
    wrong = tmp_path / "wrong.pt"
    torch.save({"conv.weight": torch.zeros(2, 2)}, wrong)
    with pytest.raises(ConfigError, match="ResNet-50"):
        FrozenBackbone("resnet50", wrong)
    for name in ("clip_vitl14", "t3"):
        with pytest.raises(ConfigError, match="state dict"):
            build_model(tiny_cfg(kind="pool_mlp", modalities=["rgb"], encoder=name, encoder_weights=str(wrong)), SHAPES)


def test_resnet50_loads_a_torchvision_state_dict_and_stays_frozen(tmp_path):
    torch.manual_seed(0)
    ref = ResNet50()
    sd = dict(ref.state_dict())
    sd["fc.weight"], sd["fc.bias"] = torch.zeros(1000, 2048), torch.zeros(1000)  # torchvision's classifier: ignored
    path = tmp_path / "resnet50.pth"
    torch.save(sd, path)
    model = build_model(tiny_cfg(kind="pool_mlp", modalities=["tactile"], encoder="resnet50", encoder_weights=str(path)),
                        {"tactile": [T, 6, 32, 32]})
    enc = model.encoders["tactile"]
    assert isinstance(enc, FrameEncoder) and enc.out_dim == 2048 and enc.frames == 2
    assert not any(p.requires_grad for p in enc.parameters())
    model.train()
    assert not enc.backbone.net.training  # BatchNorm keeps the pretrained statistics
    x = torch.rand(2, T, 6, 32, 32)
    frame = x[0, 0, :3][None]
    with torch.no_grad():
        mean, std = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        torch.testing.assert_close(enc.backbone(frame), ref.eval()((frame - mean) / std))
        logit, probes = model({"tactile": x}, {"tactile": torch.ones(2, T)})
    assert logit.shape == (2,) and probes.shape == (2, 1)
    assert sum(p.numel() for p in model.parameters() if p.requires_grad) == 2048 * 8 + 8 + 8 + 1 + 2048 + 1


class _FakeBackbone(nn.Module):
    out_dim = 4

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 4)
        self.calls = 0
        self.frames = 0

    def forward(self, x):
        self.calls += 1
        self.frames += x.shape[0]
        return self.lin(x.mean(dim=(2, 3)))


def test_feature_cache_runs_the_backbone_once_per_frame():
    torch.manual_seed(0)
    fake = _FakeBackbone()
    cache = FeatureCache(fake)
    frames = torch.rand(5, 3, 4, 4)
    frames[3] = frames[1]  # a repeated frame within the batch
    with torch.no_grad():
        direct = fake(frames)
    fake.frames = 0
    out = cache(frames)
    torch.testing.assert_close(out, direct)
    assert fake.frames == 4 and len(cache) == 4 and cache.misses == 4 and cache.hits == 1
    again = cache(torch.cat([frames[[4, 0]], torch.rand(1, 3, 4, 4)]))
    assert fake.frames == 5 and cache.hits == 3
    torch.testing.assert_close(again[:2], direct[[4, 0]])
    small = FeatureCache(fake, max_items=2)
    small(frames)
    assert len(small) == 2


def test_frame_encoder_cache_matches_and_is_bypassed_by_export():
    torch.manual_seed(0)
    enc = FrameEncoder(_FakeBackbone(), frames=2)
    x = torch.rand(6, 6, 4, 4)
    x[3] = x[0]
    with torch.no_grad():
        plain = enc(x)
    cache = enc.enable_cache()
    with torch.no_grad():
        cached = enc(x)
        cached2 = enc(x)
    torch.testing.assert_close(cached, plain)
    torch.testing.assert_close(cached2, plain)
    assert len(cache) == 10 and cache.hits == 2 + 12
    # A traced export computes the backbone and leaves the cache alone.
    n = len(cache)
    ep = torch.export.export(enc, (torch.rand(3, 6, 4, 4),), dynamic_shapes=({0: torch.export.Dim("batch", min=1, max=64)},))
    torch.testing.assert_close(ep.module()(x), plain)
    assert len(cache) == n


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_gradient_norms_split_every_gradient_into_branches_fusion_and_head(name):
    from temu_models.train import BRANCH_PARTS, gradient_norms

    model = make_model(name)
    inputs, masks = batch(model, 4)
    total_loss(model, inputs, masks, labels(4)).backward()
    g = gradient_norms(model, model.modalities)
    assert set(g) == {*model.modalities, "fusion", "head"} and g["head"] > 0
    params = dict(model.named_parameters())
    sq = lambda keys: sum(float(params[k].grad.pow(2).sum()) for k in keys if params[k].grad is not None)  # noqa: E731
    for m in model.modalities:
        mine = [k for k in params if k.split(".")[0] in BRANCH_PARTS and k.split(".")[1] == m]
        assert g[m] == pytest.approx(sq(mine) ** 0.5, rel=1e-5) and g[m] > 0, m
        # what OGM scales as the branch (less the probe) is inside it
        assert {id(p) for p in model.branch_parameters(m)} - {id(p) for p in model.probes[m].parameters()} <= \
            {id(params[k]) for k in mine}
    probes = [k for k in params if k.startswith("probes.")]
    assert sum(v * v for v in g.values()) + sq(probes) == pytest.approx(sq(list(params)), rel=1e-5)
