"""The residual correction (edge.measure.correction) with the shipped ONNX model
(models/residual/residual.onnx, real onnxruntime inference): its inputs, its hook in
measure_stem (identity when disabled, the model's residual and sigma booked when enabled), its
honesty out of the training support, typed errors for unusable models, the training script's
export contract, and its effect on held-out stems of the tests' ray-casting generator
(tests/measure_synth.py; the model saw other seeds of it, see models/residual/README.md)."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from edge.measure.config import MeasureConfig
from edge.measure.correction import (
    DEFAULT_MODEL,
    IDENTITY,
    INPUTS,
    CorrectionModelError,
    OnnxCorrector,
    apply_correction,
    corrector_for,
    model_inputs,
)
from edge.measure.stem import measure_stem
from edge.measure.types import StemObservation
from edge.pipeline.config import parse_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure_synth import KINDS, synth_stem

ON = MeasureConfig(correction_enabled=True)
OFF = MeasureConfig(correction_enabled=False)
HELD_OUT_SEED = 424242  # not a seed of the model's training data (models/residual/README.md)
N_HELD_OUT = 300


def _observe(seed: int, kind: str = "ellipse"):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        points, truth = synth_stem(rng, kind)
        obs = measure_stem(points, OFF)
        if isinstance(obs, StemObservation):
            return points, truth, obs
    raise AssertionError("no observation in 50 tries")


@pytest.fixture(scope="module")
def model() -> OnnxCorrector:
    return OnnxCorrector(DEFAULT_MODEL)


@pytest.fixture(scope="module")
def held_out():
    """(uncorrected, corrected) observations and truths of N_HELD_OUT generated candidates."""
    rng = np.random.default_rng(HELD_OUT_SEED)
    pairs = []
    for i in range(N_HELD_OUT):
        points, truth = synth_stem(rng, KINDS[i % len(KINDS)])
        off = measure_stem(points, OFF)
        if isinstance(off, StemObservation):
            pairs.append((off, measure_stem(points, ON), truth))
    return pairs


def test_inputs_are_the_physical_quantities_of_the_observation():
    _, _, obs = _observe(3)
    f = obs.features
    x = model_inputs(obs.dbh_cm, f)
    assert x.dtype == np.float32 and x.shape == (len(INPUTS),) and np.all(np.isfinite(x))
    v = dict(zip(INPUTS, x.tolist(), strict=True))
    assert v["dbh_cm"] == pytest.approx(obs.dbh_cm, rel=1e-6)
    assert v["range_m"] == pytest.approx(f["range_m"], rel=1e-6)
    assert v["footprint_rel"] == pytest.approx(
        (0.0127 + 0.003 * f["range_m"]) / (obs.dbh_cm / 100), rel=1e-5)
    assert v["log_n_inliers"] == pytest.approx(math.log(f["n_inliers"]), rel=1e-5)
    assert v["residual_ratio"] == pytest.approx(f["residual_rms_m"] / f["nominal_rms_m"], rel=1e-5)
    # a missing candidate is a 0 and its indicator, never a NaN
    g = dict(f, extreme_dbh_cm=float("nan"), slices_dbh_cm=float("nan"))
    v2 = dict(zip(INPUTS, model_inputs(obs.dbh_cm, g).tolist(), strict=True))
    assert v2["has_extreme"] == v2["extreme_rel"] == v2["has_slices"] == v2["slices_rel"] == 0.0
    assert v["has_extreme"] == float(math.isfinite(f["extreme_dbh_cm"]))


def test_the_shipped_model_names_its_inputs_and_is_loaded_once(model):
    assert tuple(json.loads(model.metadata["inputs"])) == INPUTS
    assert corrector_for(True) is corrector_for(True, str(DEFAULT_MODEL))
    assert corrector_for(False) is IDENTITY
    mu, sigma, ood = model.predict(np.stack([(model.lo + model.hi) / 2] * 3))
    assert mu.shape == sigma.shape == ood.shape == (3,)
    assert np.all(np.isfinite(mu)) and np.all(sigma > 0) and not ood.any()


def test_disabled_correction_is_the_identity():
    points, _, off = _observe(5)
    again = measure_stem(points, OFF, corrector=IDENTITY)
    assert again.dbh_cm == off.dbh_cm and again.budget == off.budget
    assert off.budget["correction"] == 0.0
    assert off.dbh_cm == off.features["uncorrected_dbh_cm"]


def test_enabled_correction_applies_the_model_and_books_its_sigma(model):
    points, _, off = _observe(8)
    on = measure_stem(points, ON)
    mu, sigma, _ = model.predict(model_inputs(off.dbh_cm, off.features)[None, :])
    assert on.dbh_cm == pytest.approx(off.dbh_cm + mu[0], abs=1e-9)
    assert on.budget["correction"] == pytest.approx(sigma[0], rel=1e-9)
    assert on.sigma_dbh_systematic_cm**2 == pytest.approx(
        off.sigma_dbh_systematic_cm**2 + sigma[0] ** 2, rel=1e-9)
    assert on.sigma_dbh_random_cm == off.sigma_dbh_random_cm  # the correction is systematic
    total = math.sqrt(sum(s**2 for s in on.budget.values()))
    assert total == pytest.approx(on.sigma_dbh_cm, rel=1e-9)
    assert (on.east_m, on.north_m) == (off.east_m, off.north_m)


def test_offline_correction_of_an_observation_equals_the_hook(model):
    points, _, off = _observe(13, "lobed")
    on = measure_stem(points, ON)
    again = apply_correction(off, model)
    assert again.dbh_cm == on.dbh_cm
    assert again.sigma_dbh_systematic_cm == pytest.approx(on.sigma_dbh_systematic_cm, rel=1e-12)
    assert again.budget == pytest.approx(on.budget, rel=1e-12)
    assert apply_correction(off, IDENTITY).dbh_cm == off.dbh_cm


def test_out_of_support_inputs_say_so_in_the_sigma(model):
    _, _, obs = _observe(11)
    x = model_inputs(obs.dbh_cm, obs.features)
    far = x.copy()
    far[INPUTS.index("dbh_cm")] = 10 * model.hi[INPUTS.index("dbh_cm")]
    far[INPUTS.index("range_m")] = 10 * model.hi[INPUTS.index("range_m")]
    mu, sigma, ood = model.predict(np.stack([x, far]))
    assert not ood[0] and ood[1]
    assert sigma[1] >= abs(mu[1]) and sigma[1] > 0


def test_unusable_models_are_typed_errors(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    with pytest.raises(CorrectionModelError, match="no residual model"):
        OnnxCorrector(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(CorrectionModelError, match="cannot load"):
        OnnxCorrector(junk)
    # a valid ONNX graph trained on other inputs
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", 3])
    y = helper.make_tensor_value_info("residual_cm", TensorProto.FLOAT, ["n", 3])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["residual_cm"])], "g", [x], [y])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    m.metadata_props.add(key="inputs", value=json.dumps(["a", "b", "c"]))
    other = tmp_path / "other.onnx"
    onnx.save(m, str(other))
    with pytest.raises(CorrectionModelError, match="trained on inputs"):
        OnnxCorrector(other)
    points, _, _ = _observe(5)
    with pytest.raises(CorrectionModelError):
        measure_stem(points, dataclasses.replace(ON, correction_model=str(other)))


def test_config_file_switches_the_correction():
    cfg = parse_config('[measure]\ncorrection_enabled = true\ncorrection_model = "m.onnx"\n')
    assert cfg.measure.correction_enabled and cfg.measure.correction_model == "m.onnx"
    assert "correction_enabled" in parse_config("").to_toml()


def test_held_out_stems_of_an_independent_generator(held_out):
    """Stems of a seed the model never saw: the correction must not make the DBH worse, must keep
    the bias small, and the corrected intervals must stay calibrated."""
    assert len(held_out) >= 0.75 * N_HELD_OUT
    true = np.array([t.dbh_cm for _, _, t in held_out])
    off = np.array([o.dbh_cm for o, _, _ in held_out])
    on = np.array([o.dbh_cm for _, o, _ in held_out])
    sig = np.array([o.sigma_dbh_cm for _, o, _ in held_out])
    mae_off, mae_on = np.mean(np.abs(off - true)), np.mean(np.abs(on - true))
    assert mae_on <= mae_off, (mae_on, mae_off)
    assert abs(np.mean(on - true)) <= 0.5
    assert 0.90 <= np.mean(np.abs(on - true) <= 1.96 * sig) <= 0.98


def test_training_script_exports_what_the_runtime_loads(tmp_path):
    """models/residual: dataset rows -> train.py (torch, training-only extra) -> an ONNX file that
    OnnxCorrector loads and that computes what the torch ensemble computes."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    sys.path.insert(0, str(DEFAULT_MODEL.parent))
    import dataset
    import train

    from edge.pipeline.config import EdgeConfig

    rows = dataset.synth_rows(40, 99, EdgeConfig(measure=OFF))
    dataset.write_rows(tmp_path / "synth_99.csv", rows)
    d = train.load(tmp_path)
    assert len(d["r"]) == len(rows) and np.allclose(d["r"], d["true"] - d["dbh"])
    out = tmp_path / "m.onnx"
    train.main([str(tmp_path), "--members", "2", "--epochs", "3", "--out", str(out)])
    c = OnnxCorrector(out)
    assert np.allclose(c.lo, d["x"].min(0)) and np.allclose(c.hi, d["x"].max(0))
    mu, sigma, ood = c.predict(d["x"])
    assert np.all(np.isfinite(mu)) and np.all(sigma > 0) and not ood.any()
    # the exported graph computes what the torch ensemble computes
    torch.manual_seed(1)
    std = np.where(d["x"].std(0) > 0, d["x"].std(0), 1.0)
    ens = train.Ensemble([train.Member(d["x"].mean(0), std) for _ in range(3)]).eval()
    train.export(ens, d["x"], tmp_path / "e.onnx", {})
    with torch.no_grad():
        t_mu, t_sigma = (v.numpy() for v in ens(torch.tensor(d["x"])))
    o_mu, o_sigma, _ = OnnxCorrector(tmp_path / "e.onnx").predict(d["x"])
    assert np.allclose(o_mu, t_mu, atol=1e-4) and np.allclose(o_sigma, t_sigma, atol=1e-4)
