"""The training recipes (DRS, OGM, ρ, τ-normalisation, schedule) and train() on a synthetic in-memory
dataset with a tiny stand-in model (same contract as temu_models.models.SlipModel)."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.nn import functional as F

from temu_models import recipes, train as train_mod
from temu_models.config import ConfigError, ModelConfig, RunConfig, TrainConfig
from temu_models.data import Dataset
from temu_models.recipes import (
    DeferredResampler,
    TwoLogitHead,
    apply_ogm,
    discrepancy_ratio,
    modality_confidence,
    ogm_coefficients,
    pos_weight,
    step_lr,
    tau_normalize,
    two_logits_to_slip,
)
from temu_models.train import save_checkpoint, train

# ----------------------------------------------------------------------------- stand-ins


class TinyNoHook(nn.Module):
    """SlipModel contract: per-modality encoder → masked mean → probe; concat → dropout → head."""

    def __init__(self, cfg: ModelConfig, shapes: dict, dim: int = 8):
        super().__init__()
        self.modalities = list(cfg.modalities)
        self.encoders = nn.ModuleDict(
            {m: nn.Linear(int(np.prod(shapes[m][1:])), dim) for m in self.modalities})
        self.probes = nn.ModuleDict({m: nn.Linear(dim, 1) for m in self.modalities})
        self.drop = nn.Dropout(0.2)
        self.head = nn.Linear(dim * len(self.modalities), 1)
        self._aux = cfg.aux_weight

    def forward(self, inputs, masks):
        embs = []
        for m in self.modalities:
            x = inputs[m]
            B, T = x.shape[:2]
            h = torch.tanh(self.encoders[m](x.reshape(B, T, -1)))
            w = masks[m][..., None]
            embs.append((h * w).sum(1) / w.sum(1).clamp_min(1.0))
        probes = torch.cat([self.probes[m](e) for m, e in zip(self.modalities, embs)], dim=1)
        return self.head(self.drop(torch.cat(embs, dim=-1))).squeeze(-1), probes

    def aux_weight(self):
        return self._aux


class Tiny(TinyNoHook):
    def modality_parameters(self, name):
        return list(self.encoders[name].parameters()) + list(self.probes[name].parameters())


class Builds:
    """A build_model hook that counts its calls."""

    def __init__(self, cls=Tiny):
        self.cls, self.calls = cls, 0

    def __call__(self, cfg, shapes):
        self.calls += 1
        return self.cls(cfg, shapes)


def synthetic(n: int = 300, seed: int = 0, spec_extra: dict | None = None, val: bool = True) -> Dataset:
    rng = np.random.default_rng(seed)
    labels = np.zeros(n, np.float32)
    labels[rng.choice(n, n // 5, replace=False)] = 1.0  # 80/20
    ft = rng.normal(size=(n, 4, 5, 6)).astype(np.float32)
    ft[:, :, :, 2] += 1.5 * labels[:, None, None]  # F/T carries the label
    proprio = rng.normal(size=(n, 4, 15)).astype(np.float32)
    proprio[:, :, 0] += 0.3 * labels[:, None]
    masks = {"ft": np.ones((n, 4), np.float32), "proprio": np.ones((n, 4), np.float32)}
    masks["ft"][: n // 10, 3] = 0.0
    parts = np.array(["train"] * n, dtype=object)
    r = rng.random(n)
    if val:
        parts[r > 0.7] = "val"
    parts[r > 0.85] = "test"
    spec = {"timesteps": 4, "version": 1, **(spec_extra or {})}
    return Dataset(root=Path("/mem/synthetic"), spec=spec,
                   info={"inputs": {"ft": [4, 5, 6], "proprio": [4, 15]}, "spec_id": "0123456789abcdef"},
                   inputs={"ft": ft, "proprio": proprio}, masks=masks, labels=labels,
                   splits={"random": parts, "objects": parts.copy(), "poses": parts.copy()}, hash="h" * 64)


def small_cfg(**train_kw) -> RunConfig:
    kw = dict(iterations=30, batch_size=32, lr=0.05, step_at=20, drs=True, drs_start=15, drs_sigma=0.5,
              log_every=5, seed=0)
    kw.update(train_kw)
    return RunConfig(model=ModelConfig(kind="rnn_fusion", modalities=["ft", "proprio"], aux_weight=0.1),
                     train=TrainConfig(**kw))


def ck_of(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def same_state(a: dict, b: dict, keys=None) -> bool:
    keys = keys if keys is not None else a.keys()
    return set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in keys)


# ----------------------------------------------------------------------------- pos_weight, DRS


def test_pos_weight_is_neg_over_pos_and_guards_zero():
    assert pos_weight([0, 0, 0, 1]) == 3.0
    assert pos_weight(np.array([0.0, 1.0, 1.0, 1.0])) == pytest.approx(1 / 3)
    assert pos_weight([0, 0]) == 1.0 and pos_weight([1, 1]) == 1.0 and pos_weight([]) == 1.0


def _labels(n=1000, pos=200):
    y = np.zeros(n)
    y[np.random.default_rng(1).choice(n, pos, replace=False)] = 1
    return y


def _pos_share(s: DeferredResampler, its) -> float:
    return float(np.mean(np.concatenate([s.labels[s.batch(i)] for i in its])))


def test_drs_before_start_keeps_the_data_balance():
    s = DeferredResampler(_labels(), start_iter=50, sigma=1.0, seed=0, batch_size=200)
    assert not s.resampling(49) and s.resampling(50)
    # five batches are one epoch without replacement: exactly the data's 20 %
    assert _pos_share(s, range(5)) == pytest.approx(0.2)
    assert sorted(np.concatenate([s.batch(i) for i in range(5)])) == list(range(1000))
    assert _pos_share(s, range(50)) == pytest.approx(0.2)


@pytest.mark.parametrize("sigma,want", [(1.0, 0.5), (0.5, 1 / 3), (0.0, 0.2)])
def test_drs_after_start_rebalances_with_strength_sigma(sigma, want):
    s = DeferredResampler(_labels(), start_iter=10, sigma=sigma, seed=0, batch_size=200)
    assert s.class_share()[1] == pytest.approx(want)
    assert s.class_share(resampled=False)[1] == pytest.approx(0.2)
    assert abs(_pos_share(s, range(10, 60)) - want) < 0.02  # 10 000 draws: sd ≈ 0.005


def test_drs_is_deterministic_given_the_seed():
    a = DeferredResampler(_labels(), start_iter=5, sigma=0.5, seed=7, batch_size=64)
    b = DeferredResampler(_labels(), start_iter=5, sigma=0.5, seed=7, batch_size=64)
    c = DeferredResampler(_labels(), start_iter=5, sigma=0.5, seed=8, batch_size=64)
    for it in (0, 3, 4, 5, 9, 40):
        assert np.array_equal(a.batch(it), b.batch(it))
    assert not np.array_equal(a.batch(0), c.batch(0)) and not np.array_equal(a.batch(9), c.batch(9))
    # a batch depends only on its iteration (a resumed run draws the same batches), also off = None
    later = [a.batch(i) for i in (40, 9, 0)]
    assert all(np.array_equal(x, b.batch(i)) for x, i in zip(later, (40, 9, 0)))
    off = DeferredResampler(_labels(), start_iter=None, sigma=1.0, seed=0, batch_size=200)
    assert not off.resampling(10**6) and _pos_share(off, range(5, 10)) == pytest.approx(0.2)


def test_drs_batch_larger_than_the_data_wraps_epochs():
    s = DeferredResampler([0, 1, 0], start_iter=None, sigma=0.0, seed=0, batch_size=7)
    b = s.batch(0)
    assert len(b) == 7 and set(b) == {0, 1, 2}


# ----------------------------------------------------------------------------- s, ρ, OGM

L3 = math.log(3.0)  # σ(ln 3) = 0.75


def test_confidence_and_rho_by_hand():
    # rows: y = 1, y = 0; columns: modalities a, b, c
    logits = torch.tensor([[L3, 0.0, -L3],
                           [-L3, 0.0, 0.0]])
    y = torch.tensor([1.0, 0.0])
    s = modality_confidence(logits, y)
    # a: (0.75 + 0.75)/2, b: (0.5 + 0.5)/2, c: (0.25 + 0.5)/2
    assert torch.allclose(s, torch.tensor([0.75, 0.5, 0.375]))
    rho = discrepancy_ratio(s)
    want = torch.tensor([0.75 / ((0.5 + 0.375) / 2), 0.5 / ((0.75 + 0.375) / 2), 0.375 / ((0.75 + 0.5) / 2)])
    assert torch.allclose(rho, want)  # 1.714…, 0.888…, 0.6
    # eq. 2 with batch sums gives the same ratio
    sums = torch.tensor([1.5, 1.0, 0.75])
    assert torch.allclose(discrepancy_ratio(sums), want)
    k = ogm_coefficients(rho, alpha=0.5)
    assert torch.allclose(k, torch.tensor([1 - math.tanh(0.5 * want[0].item()), 1.0, 1.0]))
    assert discrepancy_ratio(torch.tensor([0.7])).tolist() == [1.0]


def test_ogm_k_is_one_unless_dominant():
    rho = torch.tensor([0.2, 0.999, 1.0, 1.0001, 3.0])
    k = ogm_coefficients(rho, alpha=0.3)
    assert k[:3].tolist() == [1.0, 1.0, 1.0]
    assert torch.allclose(k[3:], 1 - torch.tanh(0.3 * rho[3:]))
    assert (k[3:] < 1).all()
    # a probe much more confident than the others dominates: only it is slowed down
    y = torch.tensor([1.0, 0.0, 1.0, 0.0])
    sign = 2 * y - 1
    logits = torch.stack([6 * sign, 0.1 * sign, -0.2 * sign], dim=1)
    k = ogm_coefficients(discrepancy_ratio(modality_confidence(logits, y)), alpha=0.5)
    assert k[0] < 1 and k[1:].tolist() == [1.0, 1.0]


@pytest.mark.parametrize("cls", [Tiny, TinyNoHook])
def test_apply_ogm_scales_exactly_that_modalitys_gradients(cls):
    torch.manual_seed(0)
    ds = synthetic(40)
    model = cls(ModelConfig(kind="rnn_fusion", modalities=["ft", "proprio"]), ds.info["inputs"]).eval()
    x = {n: torch.from_numpy(ds.inputs[n]) for n in model.modalities}
    m = {n: torch.from_numpy(ds.masks[n]) for n in model.modalities}
    y = torch.from_numpy(ds.labels)
    slip, probes = model(x, m)
    loss = nn.functional.binary_cross_entropy_with_logits(slip, y) + sum(
        nn.functional.binary_cross_entropy_with_logits(probes[:, j], y) for j in range(2))
    loss.backward()
    before = {n: p.grad.clone() for n, p in model.named_parameters()}
    apply_ogm(model, torch.tensor([0.25, 1.0]))
    ft_names = {n for n, _ in model.named_parameters() if ".ft." in f".{n}"}
    assert ft_names == {"encoders.ft.weight", "encoders.ft.bias", "probes.ft.weight", "probes.ft.bias"}
    for n, p in model.named_parameters():
        want = before[n] * 0.25 if n in ft_names else before[n]
        assert torch.equal(p.grad, want), n
    with pytest.raises(ValueError):
        apply_ogm(model, torch.tensor([1.0]))


def test_fallback_name_matching():
    class Named(nn.Module):
        def __init__(self):
            super().__init__()
            self.ft_encoder = nn.Linear(2, 2)
            self.probe_ft = nn.Linear(2, 1)
            self.top_cam_enc = nn.Linear(2, 2)
            self.fusion = nn.Linear(2, 2)

    m = Named()
    got = {id(p) for p in recipes.modality_parameters(m, "ft")}
    want = {id(p) for mod in (m.ft_encoder, m.probe_ft) for p in mod.parameters()}
    assert got == want
    assert {id(p) for p in recipes.modality_parameters(m, "top_cam")} == {id(p) for p in m.top_cam_enc.parameters()}
    assert recipes.modality_parameters(m, "rgb") == []


# ----------------------------------------------------------------------------- τ-normalisation, schedule


def test_tau_normalisation():
    w = torch.tensor([[3.0, 4.0], [0.5, 0.0]])
    assert torch.equal(tau_normalize(w, 0.0), w)
    n1 = tau_normalize(w, 1.0)
    assert torch.allclose(n1.norm(dim=1), torch.ones(2))
    assert torch.allclose(n1, torch.tensor([[0.6, 0.8], [1.0, 0.0]]))
    assert torch.allclose(tau_normalize(w, 0.5).norm(dim=1), w.norm(dim=1).sqrt())


def test_two_logits_to_one_slip_logit():
    logits = torch.tensor([[0.3, 1.3], [2.0, -1.0]])
    slip = two_logits_to_slip(logits)
    assert torch.allclose(slip, torch.tensor([1.0, -3.0]))
    # σ(l1 − l0) is the softmax probability of class 1, so BCE on it is the two-logit cross-entropy
    assert torch.allclose(torch.sigmoid(slip), logits.softmax(-1)[:, 1])
    y = torch.tensor([1.0, 0.0])
    assert torch.allclose(nn.functional.binary_cross_entropy_with_logits(slip, y),
                          nn.functional.cross_entropy(logits, y.long()))
    torch.manual_seed(0)
    head = TwoLogitHead(5)
    x = torch.randn(7, 5)
    assert head(x).shape == (7, 1)
    assert torch.allclose(head(x)[:, 0], two_logits_to_slip(head.logits(x)))
    lin = head.to_linear(tau=1.0)
    wn = tau_normalize(head.weight.detach(), 1.0)
    assert torch.allclose(lin(x)[:, 0], x @ (wn[1] - wn[0]))
    assert torch.allclose(head.to_linear()(x), head(x))


def test_step_lr():
    assert step_lr(0.01, 0, 300, 0.1) == 0.01
    assert step_lr(0.01, 299, 300, 0.1) == 0.01
    assert step_lr(0.01, 300, 300, 0.1) == pytest.approx(0.001)
    assert step_lr(1.0, 700, [300, 600], 0.5) == 0.25


# ----------------------------------------------------------------------------- train()


def test_train_lowers_the_loss_and_logs_rho(tmp_path):
    res = train(synthetic(), small_cfg(iterations=40, drs=False), tmp_path, progress=False, build_model=Builds())
    losses = [h["loss"] for h in res.history]
    assert len(losses) == 40
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])
    assert set(res.history[0]["rho"]) == {"ft", "proprio"} and "k" not in res.history[0]
    vals = [h for h in res.history if "val_loss" in h]
    assert [h["iter"] for h in vals] == [4, 9, 14, 19, 24, 29, 34, 39]
    assert res.best_val == pytest.approx(min(h["val_loss"] for h in vals))
    assert isinstance(res.model, Tiny) and not res.model.training
    ck = ck_of(res.checkpoint)
    assert ck["iteration"] == 40 and ck["finished"] and ck["spec"] == synthetic().spec
    assert ck["spec_id"] == "0123456789abcdef" and ck["dataset_hash"] == "h" * 64
    assert ck["config"]["train"]["iterations"] == 40 and len(ck["history"]) == 40
    assert ck["pos_weight"] == pytest.approx(pos_weight(synthetic().split("random", "train").labels))
    # `model` is the best state, in the plain build form; the returned model holds it
    assert same_state(ck["model"], {k: v for k, v in res.model.state_dict().items()})
    fresh = Tiny(small_cfg().model, synthetic().info["inputs"])
    fresh.load_state_dict(ck["model"])
    assert (tmp_path / "history.json").is_file()


def test_drs_switches_on_at_drs_start_in_training(tmp_path):
    res = train(synthetic(), small_cfg(iterations=20, drs_start=8, drs_sigma=1.0, step_at=15), tmp_path, progress=False,
                build_model=Builds())
    assert [h["drs"] for h in res.history] == [False] * 8 + [True] * 12
    assert np.mean([h["batch_pos"] for h in res.history[8:]]) > 0.35
    assert [h["lr"] for h in res.history[14:16]] == [0.05, pytest.approx(0.005)]


def test_same_seed_same_weights(tmp_path):
    a = train(synthetic(), small_cfg(iterations=15), tmp_path / "a", progress=False, build_model=Builds())
    b = train(synthetic(), small_cfg(iterations=15), tmp_path / "b", progress=False, build_model=Builds())
    c = train(synthetic(), small_cfg(iterations=15, seed=1), tmp_path / "c", progress=False, build_model=Builds())
    ka, kb, kc = ck_of(a.checkpoint), ck_of(b.checkpoint), ck_of(c.checkpoint)
    assert same_state(ka["train_model"], kb["train_model"]) and same_state(ka["model"], kb["model"])
    assert not same_state(ka["train_model"], kc["train_model"])
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b.history]


def test_checkpoint_resumes_exactly(tmp_path):
    ds = synthetic()
    full = train(ds, small_cfg(iterations=20), tmp_path / "full", progress=False, build_model=Builds())
    part = train(ds, small_cfg(iterations=10), tmp_path / "part", progress=False, build_model=Builds())
    assert ck_of(part.checkpoint)["iteration"] == 10
    # resuming a finished run with the same config stays at its iteration
    again = train(ds, small_cfg(iterations=10), tmp_path / "part", progress=False, resume=True, build_model=Builds())
    assert again.iteration == 10 and ck_of(part.checkpoint)["iteration"] == 10 and len(again.history) == 10
    assert same_state(again.model.state_dict(), part.model.state_dict())
    # extending it to 20 iterations is the uninterrupted run, bit for bit (batches, dropout, momentum)
    res = train(ds, small_cfg(iterations=20), tmp_path / "part", progress=False, resume=True, build_model=Builds())
    a, b = ck_of(full.checkpoint), ck_of(res.checkpoint)
    assert b["iteration"] == 20
    assert same_state(a["train_model"], b["train_model"]) and same_state(a["model"], b["model"])
    assert [h["loss"] for h in full.history] == [h["loss"] for h in res.history]
    assert a["best_val"] == b["best_val"] and a["best_iteration"] == b["best_iteration"]


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint({"iteration": 1}, path)

    def broken_save(obj, fh):
        fh.write(b"partial bytes")
        raise OSError("disk full")

    monkeypatch.setattr(train_mod.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint({"iteration": 2}, path)
    monkeypatch.undo()
    assert ck_of(path) == {"iteration": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temporary left behind
    # train() writes through it (tmp file + os.replace onto checkpoint.pt)
    replaced = []
    real_replace = train_mod.os.replace
    monkeypatch.setattr(train_mod.os, "replace", lambda a, b: (replaced.append((Path(a), Path(b))), real_replace(a, b)))
    train(synthetic(), small_cfg(iterations=5), tmp_path / "run", progress=False, build_model=Builds())
    ck_moves = [(a, b) for a, b in replaced if b.name == "checkpoint.pt"]
    assert ck_moves and all(a.parent == b.parent and a != b for a, b in ck_moves)


def test_two_stage_freezes_all_but_the_head(tmp_path):
    ds = synthetic()
    cfg = dict(two_stage=True, step_at=10, drs_sigma=1.0, drs_start=999)
    pre = train(ds, small_cfg(iterations=11, **cfg), tmp_path / "a", progress=False, build_model=Builds())
    res = train(ds, small_cfg(iterations=20, **cfg), tmp_path / "b", progress=False, build_model=Builds())
    a, b = ck_of(pre.checkpoint)["train_model"], ck_of(res.checkpoint)["train_model"]
    body = [k for k in a if not k.startswith("head.")]
    assert same_state(a, b, body)  # nothing but the head moved after step_at
    assert not torch.equal(a["head.weight"], b["head.weight"])
    assert [h["stage"] for h in res.history] == [1] * 10 + [2] * 10
    assert [h["drs"] for h in res.history] == [False] * 10 + [True] * 10  # DRS from the fine-tune stage
    assert all(p.requires_grad for p in res.model.parameters())  # the returned model is unfrozen
    with pytest.raises(ConfigError, match="step_at"):
        train(ds, small_cfg(iterations=10, two_stage=True, step_at=10), tmp_path / "c", progress=False,
              build_model=Builds())


def test_history_logs_each_parts_gradient_norm_and_the_logit_spread(tmp_path):
    ds = synthetic()
    res = train(ds, small_cfg(iterations=20, two_stage=True, step_at=10, drs_start=999), tmp_path, progress=False,
                build_model=Builds())
    for h in res.history:
        assert set(h["grad"]) == {"ft", "proprio", "fusion", "head"} and h["logit_std"] >= 0.0
        assert h["grad"]["fusion"] == 0.0  # Tiny has no fusion block: nothing but encoders, probes and head
    assert all(h["grad"]["ft"] > 0 and h["grad"]["head"] > 0 for h in res.history[:10])
    # the fine-tune stage trains the head only: the encoders get no gradient
    assert all(h["grad"]["ft"] == 0.0 == h["grad"]["proprio"] and h["grad"]["head"] > 0 for h in res.history[10:])

    # the figures are the gradients' norms, grouped by part (a block outside encoders/head/probes is `fusion`)
    from temu_models.train import gradient_norms

    class Fused(Tiny):
        def __init__(self, cfg, shapes):
            super().__init__(cfg, shapes)
            self.mix = nn.Linear(16, 16, bias=False)

        def forward(self, inputs, masks):
            slip, probes = super().forward(inputs, masks)
            return slip + self.mix.weight.sum() * 0.01, probes

    torch.manual_seed(0)
    model = Fused(small_cfg().model, ds.info["inputs"])
    x = {n: torch.from_numpy(ds.inputs[n][:32]) for n in model.modalities}
    m = {n: torch.from_numpy(ds.masks[n][:32]).float() for n in model.modalities}
    slip, probes = model(x, m)
    (F.binary_cross_entropy_with_logits(slip, torch.from_numpy(ds.labels[:32]).float()) + probes.sum()).backward()
    norm = lambda mod: float(torch.cat([p.grad.flatten() for p in mod.parameters()]).norm())  # noqa: E731
    want = {"ft": norm(model.encoders["ft"]), "proprio": norm(model.encoders["proprio"]), "head": norm(model.head),
            "fusion": norm(model.mix)}
    assert all(v > 0 for v in want.values()) and norm(model.probes) > 0
    assert gradient_norms(model, model.modalities) == pytest.approx(want, rel=1e-5)  # the probes' are left out


def test_ogm_run_logs_k_from_rho(tmp_path):
    res = train(synthetic(), small_cfg(iterations=12, ogm=True, ogm_alpha=0.5), tmp_path, progress=False,
                build_model=Builds())
    for h in res.history:
        for n, r in h["rho"].items():
            assert h["k"][n] == pytest.approx(1 - math.tanh(0.5 * r) if r > 1 else 1.0, rel=1e-6)
    assert any(min(h["k"].values()) < 1 for h in res.history)  # ft's probe dominates on this data
    with pytest.raises(ConfigError, match="aux_weight"):
        cfg = small_cfg(ogm=True)
        cfg.model.aux_weight = 0.0
        train(synthetic(), cfg, tmp_path / "x", progress=False, build_model=Builds())


def test_tau_norm_exports_a_one_logit_head(tmp_path):
    ds = synthetic(val=False)  # no val part: the kept state is the last one
    res = train(ds, small_cfg(iterations=10, tau_norm=True, tau=1.0), tmp_path, progress=False, build_model=Builds())
    ck = ck_of(res.checkpoint)
    w2 = ck["train_model"]["head.weight"]
    assert w2.shape == (2, 16)  # trained with two class weight vectors
    wn = tau_normalize(w2, 1.0)
    assert torch.allclose(ck["model"]["head.weight"], (wn[1] - wn[0])[None])
    assert torch.equal(ck["model"]["head.bias"], torch.zeros(1))
    assert isinstance(res.model.head, nn.Linear) and res.model.head.out_features == 1
    Tiny(small_cfg().model, ds.info["inputs"]).load_state_dict(ck["model"])  # the plain build loads it
    assert math.isnan(res.best_val)


def test_refusals_come_before_training(tmp_path):
    ds = synthetic()
    build = Builds()
    for mods, word in ((["ft", "sonar"], "sonar"), (["ft", "tactile"], "tactile")):
        cfg = small_cfg()
        cfg.model.modalities = mods
        with pytest.raises(ConfigError, match=word):
            train(ds, cfg, tmp_path / word, progress=False, build_model=build)
        assert not (tmp_path / word / "checkpoint.pt").exists()
    cfg = small_cfg()
    cfg.model.encoder, cfg.model.encoder_weights = "resnet50", str(tmp_path / "resnet50.pt")
    with pytest.raises(ConfigError, match="resnet50.pt"):
        train(ds, cfg, tmp_path / "w", progress=False, build_model=build)
    with pytest.raises(ConfigError, match="no checkpoint"):
        train(ds, small_cfg(), tmp_path / "none", progress=False, resume=True, build_model=build)
    assert build.calls == 0
    # resuming on another spec, or with another recipe, is refused before training
    train(ds, small_cfg(iterations=5), tmp_path / "run", progress=False, build_model=build)
    calls = build.calls
    with pytest.raises(ConfigError, match="spec"):
        train(synthetic(spec_extra={"hop_ns": 1}), small_cfg(iterations=10), tmp_path / "run", progress=False,
              resume=True, build_model=build)
    with pytest.raises(ConfigError, match="train.lr"):
        train(ds, small_cfg(iterations=10, lr=0.1), tmp_path / "run", progress=False, resume=True, build_model=build)
    assert build.calls == calls and ck_of(tmp_path / "run" / "checkpoint.pt")["iteration"] == 5


def test_cli_reports_errors(tmp_path, capsys):
    cfg = tmp_path / "run.json"
    cfg.write_text(small_cfg().to_json())
    assert train_mod.main(["--dataset", str(tmp_path / "nope"), "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "spec.json" in capsys.readouterr().err


def test_probes_without_aux_loss_are_fitted_detached(tmp_path):
    class NoProbeFit(Tiny):
        def probe_parameters(self):
            return []

    ds = synthetic()
    cfg = small_cfg(iterations=15)
    cfg.model.aux_weight = 0.0
    fit = train(ds, cfg, tmp_path / "fit", progress=False, build_model=Builds())
    off = train(ds, cfg, tmp_path / "off", progress=False, build_model=Builds(NoProbeFit))
    a, b = ck_of(fit.checkpoint)["train_model"], ck_of(off.checkpoint)["train_model"]
    probes = [k for k in a if k.startswith("probes.")]
    assert same_state(a, b, [k for k in a if k not in probes])  # the model learns the same
    assert all(not torch.equal(a[k], b[k]) for k in probes)  # but the probes were fitted
    assert fit.history[0]["probes"] == "detached" and off.history[0]["probes"] == "none"
    assert all(h["aux_loss"] > 0 for h in fit.history)


def test_with_the_real_models_if_present(tmp_path):
    models = pytest.importorskip("temu_models.models")
    ds = synthetic(120)
    for kind, extra in (("rnn_fusion", dict(ogm=True, tau_norm=True)), ("bottleneck", dict(two_stage=True, step_at=4))):
        cfg = small_cfg(iterations=6, log_every=3, **extra)
        cfg.model = ModelConfig(kind=kind, modalities=["ft", "proprio"], embed_dim=8, mlp_hidden=8, rnn_hidden=8,
                                rnn_layers=1, d_model=8, heads=2, layers=1, ff_dim=8, bottleneck_tokens=2,
                                bottleneck_layers=1)
        res = train(ds, cfg, tmp_path / kind, progress=False)
        fresh = models.build_model(cfg.model, ds.info["inputs"])
        fresh.load_state_dict(ck_of(res.checkpoint)["model"])  # what cli.py / export.py load
        assert len(res.history) == 6 and set(res.history[0]["rho"]) == {"ft", "proprio"}


def test_log_inputs_train_with_the_datasets_normalisation_and_export_only_beside_it(tmp_path):
    models = pytest.importorskip("temu_models.models")
    from temu_models.export import export

    norm = {"ft_mean": [0.1, 0.2, 9.0, 0.0, 0.01, -0.01], "ft_std": [0.5, 0.5, 2.0, 0.02, 0.02, 0.02],
            "proprio_mean": [0.0] * 12 + [0.05, 15.0, 15.0], "proprio_std": [1.0] * 12 + [0.02, 5.0, 5.0]}
    ds = synthetic(120, spec_extra={"normalization": norm})
    cfg = small_cfg(iterations=4, log_every=2)
    cfg.model = ModelConfig(kind="bottleneck", modalities=["ft", "proprio"], tare=["ft"], log_inputs=["ft", "proprio"],
                            embed_dim=8, mlp_hidden=8, d_model=8, heads=2, layers=1, ff_dim=8, bottleneck_tokens=2,
                            bottleneck_layers=1)
    # Without the normalisation the raw readings cannot be recovered: refused before any training.
    with pytest.raises(ConfigError, match="normalisation"):
        train(synthetic(120), cfg, tmp_path / "bare", progress=False)
    assert not (tmp_path / "bare" / "checkpoint.pt").exists()
    res = train(ds, cfg, tmp_path / "run", progress=False)
    want = torch.tensor(norm["proprio_mean"]) / torch.tensor(norm["proprio_std"])
    assert torch.allclose(ck_of(res.checkpoint)["model"]["log_offset_proprio"], want)
    fresh = models.model_for(cfg.model, ds)
    fresh.load_state_dict(ck_of(res.checkpoint)["model"])
    # Exported beside another normalisation, the log channels would be of wrong raw values: refused.
    other = synthetic(120, spec_extra={"normalization": {**norm, "proprio_mean": [0.0] * 15}})
    with pytest.raises(ValueError, match="log_inputs"):
        export(res.model, other, tmp_path / "other.onnx", name="log", version="0")
    assert not (tmp_path / "other.onnx").exists()
    out = export(res.model, ds, tmp_path / "log.onnx", name="log", version="0")
    assert out["parity_max_abs"] < 1e-4


@pytest.mark.parametrize("margin", [False, True])
def test_the_lift_trains_with_the_datasets_normalisation_and_timestep_and_exports_only_beside_them(tmp_path, margin):
    models = pytest.importorskip("temu_models.models")
    from temu_models.export import export

    norm = {"ft_mean": [0.1, 0.2, 9.0, 0.0, 0.01, -0.01], "ft_std": [0.5, 0.5, 2.0, 0.02, 0.02, 0.02],
            "proprio_mean": [0.0] * 12 + [0.05, 15.0, 15.0], "proprio_std": [1.0] * 12 + [0.02, 5.0, 5.0]}
    ds = synthetic(120, spec_extra={"normalization": norm, "timestep_ns": 1_000_000_000})
    cfg = small_cfg(iterations=4, log_every=2)
    cfg.model = ModelConfig(kind="bottleneck", modalities=["ft", "proprio"], lift=True, margin=margin, embed_dim=8, mlp_hidden=8,
                            d_model=8, heads=2, layers=1, ff_dim=8, bottleneck_tokens=2, bottleneck_layers=1)
    # Without the timestep the lift's delay is unknown: refused before any training.
    with pytest.raises(ConfigError, match="timestep_ns"):
        train(synthetic(120, spec_extra={"normalization": norm}), cfg, tmp_path / "bare", progress=False)
    assert not (tmp_path / "bare" / "checkpoint.pt").exists()
    res = train(ds, cfg, tmp_path / "run", progress=False)
    ck = ck_of(res.checkpoint)["model"]
    assert torch.allclose(ck["lift_grip"], torch.tensor([15.0, 5.0])) and torch.allclose(ck["lift_ft_mean"], torch.tensor([0.1, 0.2, 9.0]))
    # The margin reads the command in newtons too (`model.margin`): its statistics travel with the rest.
    assert ("lift_command" in ck) == margin
    if margin:
        assert torch.allclose(ck["lift_command"], torch.tensor([15.0, 5.0]))
    fresh = models.model_for(cfg.model, ds)
    fresh.load_state_dict(ck)
    # Exported beside another normalisation or timestep, the lift would be read in wrong units or at the wrong
    # second: refused.
    for other in ({"normalization": {**norm, "proprio_mean": [0.0] * 15}, "timestep_ns": 1_000_000_000},
                  {"normalization": norm, "timestep_ns": 250_000_000}):
        with pytest.raises(ValueError, match="model.lift"):
            export(res.model, synthetic(120, spec_extra=other), tmp_path / "other.onnx", name="lift", version="0")
        assert not (tmp_path / "other.onnx").exists()
    # Another standardisation of the command only: wrong units for the margin, nothing the lift alone reads.
    command_moved = synthetic(120, spec_extra={"normalization": {**norm, "proprio_mean": [0.0] * 12 + [0.05, 15.0, 20.0]},
                                               "timestep_ns": 1_000_000_000})
    if margin:
        with pytest.raises(ValueError, match="lift_command"):
            export(res.model, command_moved, tmp_path / "other.onnx", name="lift", version="0")
    else:
        assert export(res.model, command_moved, tmp_path / "moved.onnx", name="lift", version="0")["parity_max_abs"] < 1e-4
    out = export(res.model, ds, tmp_path / "lift.onnx", name="lift", version="0")
    assert out["parity_max_abs"] < 1e-4


# ----------------------------------------------------------------------------- modality dropout


def test_hide_modalities_replaces_one_modality_by_its_mean():
    b, t = 64, 3
    xb = {"ft": torch.randn(b, t, 2, 6), "proprio": torch.randn(b, t, 15)}
    mb = {"ft": torch.zeros(b, t), "proprio": torch.zeros(b, t)}
    orig = {n: v.clone() for n, v in xb.items()}
    means = {"ft": torch.full((2, 6), 7.0), "proprio": torch.full((15,), -3.0)}
    hidden = train_mod.hide_modalities(xb, mb, means, 1.0, torch.Generator().manual_seed(0))
    assert (hidden.sum(1) == 1).all() and hidden[:, 0].any() and hidden[:, 1].any()
    for j, n in enumerate(["ft", "proprio"]):
        hit = hidden[:, j]
        assert torch.equal(xb[n][hit], means[n].expand_as(xb[n][hit])), "the hidden modality is its mean"
        assert (mb[n][hit] == 1).all(), "hidden = imputed and marked present, as in degraded mode"
        assert torch.equal(xb[n][~hit], orig[n][~hit]) and (mb[n][~hit] == 0).all(), "the others untouched"
    # p = 0: nothing changes; p = 0.5: about half the windows lose one.
    xb0 = {n: v.clone() for n, v in orig.items()}
    assert not train_mod.hide_modalities(xb0, mb, means, 0.0, torch.Generator()).any()
    hidden = train_mod.hide_modalities({n: v.clone() for n, v in orig.items()}, {n: torch.zeros(b, t) for n in orig},
                                       means, 0.5, torch.Generator().manual_seed(1))
    assert 16 <= int(hidden.any(1).sum()) <= 48
    with pytest.raises(ConfigError, match="modality_dropout"):
        TrainConfig(modality_dropout=1.5).validate()


def test_hide_modalities_by_weight_hides_only_the_weighted_ones_and_as_many_as_asked():
    b, t = 400, 2
    names = ["tactile", "rgb", "ft", "proprio"]
    shape = {"tactile": (t, 3, 4, 4), "rgb": (t, 3, 4, 4), "ft": (t, 2, 6), "proprio": (t, 15)}
    means = {n: torch.full(s[1:], float(j + 1)) for j, (n, s) in enumerate(shape.items())}

    def fresh():
        return ({n: torch.zeros((b,) + s) for n, s in shape.items()}, {n: torch.zeros(b, t) for n in names})

    xb, mb = fresh()
    hidden = train_mod.hide_modalities(xb, mb, means, 1.0, torch.Generator().manual_seed(3),
                                       weights={"proprio": 3.0, "tactile": 1.0})
    assert (hidden.sum(1) == 1).all() and not hidden[:, [1, 2]].any(), "rgb and ft have no weight: never hidden"
    share = hidden[:, 3].float().mean().item()
    assert 0.65 < share < 0.85, f"proprio drawn 3:1 over tactile, got {share:.2f}"
    for j, n in enumerate(names):
        assert torch.equal(xb[n][hidden[:, j]], means[n].expand_as(xb[n][hidden[:, j]]))
        assert (xb[n][~hidden[:, j]] == 0).all() and (mb[n][~hidden[:, j]] == 0).all()
    # count 2 with two weighted modalities: every hit window loses both, the others stay.
    xb, mb = fresh()
    hidden = train_mod.hide_modalities(xb, mb, means, 0.5, torch.Generator().manual_seed(4),
                                       weights={"proprio": 1.0, "tactile": 1.0}, count=2)
    hit = hidden.any(1)
    assert (hidden[hit][:, [0, 3]]).all() and not hidden[:, [1, 2]].any() and 150 < int(hit.sum()) < 250
    # uniform with count 3 of 4: one modality always stays.
    xb, mb = fresh()
    hidden = train_mod.hide_modalities(xb, mb, means, 1.0, torch.Generator().manual_seed(5), count=3)
    assert (hidden.sum(1) == 3).all() and hidden.all(0).logical_not().all()


def test_modality_dropout_weights_and_count_are_checked_against_the_model(tmp_path):
    mods = ["tactile", "rgb", "ft", "proprio"]
    TrainConfig(modality_dropout=0.3, modality_dropout_weights={"proprio": 1, "tactile": 2},
                modality_dropout_count=2).validate(mods)
    bad = [({"modality_dropout_weights": {"audio": 1.0}}, "'audio' is not one of the model's"),
           ({"modality_dropout_weights": {"ft": -1.0}}, "weight must be a number >= 0"),
           ({"modality_dropout_weights": {"ft": 0.0}}, "every weight is 0"),
           ({"modality_dropout_weights": {}}, "object of modality"),
           ({"modality_dropout_count": 0}, "integer >= 1"),
           ({"modality_dropout_count": 4}, "at most 3"),
           ({"modality_dropout_weights": {"ft": 1.0, "rgb": 1.0}, "modality_dropout_count": 3}, "at most 2")]
    for kw, msg in bad:
        with pytest.raises(ConfigError, match=msg):
            TrainConfig(modality_dropout=0.3, **kw).validate(mods)
    # through a run config file's train section, before any training
    with pytest.raises(ConfigError, match="not one of the model's"):
        train(synthetic(), small_cfg(iterations=2, modality_dropout=0.5, modality_dropout_weights={"rgb": 1.0}),
              tmp_path / "run", progress=False, build_model=Builds())
    assert not (tmp_path / "run").exists(), "refused before anything is written"


def test_training_with_modality_dropout_runs_and_is_reproducible(tmp_path):
    a = train(synthetic(), small_cfg(iterations=10, drs=False, modality_dropout=0.5), tmp_path / "a", progress=False,
              build_model=Builds())
    b = train(synthetic(), small_cfg(iterations=10, drs=False, modality_dropout=0.5), tmp_path / "b", progress=False,
              build_model=Builds())
    assert same_state(a.model.state_dict(), b.model.state_dict())
