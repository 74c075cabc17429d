"""The torch-free estimator: exported arrays, NumPy features, per-tick estimators.

The shipped ``.npz`` must be the shipped ``.pt``, and every NumPy path must compute
what torch computes: to 1e-9 against torch in float64 on the same weights (the same
sums), and to float32 rounding against torch's own float32 inference.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from controller.core.config import REPO_ROOT, EstimatorConfig
from controller.estimator import frozen, runtime, tcn
from controller.estimator.phase import circular_error_pct, phase_from_cos_sin
from controller.research.training import export_frozen_models
from controller.sim import gait

MODELS = REPO_ROOT / "configs" / "models"


@pytest.fixture(scope="module")
def torch_models() -> list[tcn.TCN]:
    return [tcn.TCN.load(MODELS / f"{s}.pt") for s in frozen.SIDES]


@pytest.fixture(scope="module")
def frozen_models() -> list[frozen.FrozenTCN]:
    return frozen.load_frozen_models(MODELS, expect=EstimatorConfig())


@pytest.fixture(scope="module")
def walk() -> gait.GaitRecording:
    subject = gait.make_subject("hemiplegic", 3)
    segs = [gait.Segment("LG", 0.7, 8.0), gait.Segment("RA", 0.6, 7.0, incline_deg=5.0)]
    return gait.simulate(subject, segs, seed=3)


def torch_f64_features(model: tcn.TCN, hip: np.ndarray, side: int) -> np.ndarray:
    m64 = tcn.TCN(model.cfg).double()
    m64.load_state_dict({k: v.double() for k, v in model.state_dict().items()})
    x = torch.as_tensor(tcn.side_inputs(hip, side).T[None], dtype=torch.float64)
    with torch.no_grad():
        return m64.features(x)[0].numpy()


def test_shipped_exports_are_the_shipped_models(
    torch_models: list[tcn.TCN], frozen_models: list[frozen.FrozenTCN]
) -> None:
    for side, (tm, fm) in enumerate(zip(torch_models, frozen_models, strict=True)):
        # A retrained .pt without a fresh export fails here.
        assert fm.meta["source_sha256"] == frozen.file_sha256(MODELS / f"{frozen.SIDES[side]}.pt")
        assert fm.meta["side"] == frozen.SIDES[side]
        state = tm.state_dict()
        exported = fm.arrays()
        assert set(exported) == set(state)
        for name, value in state.items():
            np.testing.assert_array_equal(exported[name], value.numpy(), err_msg=name)
        assert fm.config == tm.cfg and fm.rf == tm.rf == 101
        w, b = fm.head()
        tw, tb = tcn.head_numpy(tm)
        np.testing.assert_array_equal(w, tw)
        np.testing.assert_array_equal(b, tb)


def test_numpy_features_equal_torch(
    torch_models: list[tcn.TCN], frozen_models: list[frozen.FrozenTCN], walk: gait.GaitRecording
) -> None:
    hip = walk.hip_deg
    for side in (0, 1):
        tm, fm = torch_models[side], frozen_models[side]
        ours = frozen.stream_features(fm, hip, side)
        assert np.all(np.isnan(ours[: fm.rf - 1])) and np.all(np.isfinite(ours[fm.rf - 1 :]))
        valid = ours[fm.rf - 1 :]
        np.testing.assert_allclose(valid, torch_f64_features(tm, hip, side), rtol=0, atol=1e-9)
        # Against torch's float32 inference, only float32 rounding remains.
        theirs = tcn.stream_features(tm, hip, side)[fm.rf - 1 :]
        np.testing.assert_allclose(valid, theirs, rtol=0, atol=1e-5)
        with torch.no_grad():
            x = torch.as_tensor(tcn.side_inputs(hip, side).T[None], dtype=torch.float32)
            est_torch = tm(x)[0].double().numpy()
        est = frozen.estimate(fm, valid)
        np.testing.assert_allclose(est, est_torch, rtol=0, atol=1e-6)
        err = circular_error_pct(phase_from_cos_sin(est), phase_from_cos_sin(est_torch))
        assert np.max(np.abs(err)) < 1e-4  # percent of the gait cycle


@pytest.mark.parametrize("cls", [runtime.StreamingEstimator, runtime.WindowEstimator])
def test_per_tick_estimators_from_the_export_match_the_recording(
    frozen_models: list[frozen.FrozenTCN], walk: gait.GaitRecording, cls: type
) -> None:
    side = 1
    fm = frozen_models[side]
    batch = frozen.stream_features(fm, walk.hip_deg, side)
    est = cls(fm)
    worst = 0.0
    for i in range(len(walk)):
        feats = est.push(walk.hip_deg[i, side], walk.hip_deg[i, 1 - side])
        assert est.ready == (i >= fm.rf - 1)
        if est.ready:
            worst = max(worst, float(np.max(np.abs(feats - batch[i]))))
    assert worst < 1e-9
    np.testing.assert_allclose(est.estimate(feats), frozen.estimate(fm, batch[-1]), atol=1e-12)


def test_a_new_head_changes_the_estimate_and_a_wrong_one_is_refused(
    frozen_models: list[frozen.FrozenTCN],
) -> None:
    est = runtime.StreamingEstimator(frozen_models[0])
    feats = np.ones(frozen_models[0].channels)
    w, b = frozen_models[0].head()
    est.set_head(np.zeros_like(w), np.array([1.0, -1.0]))
    np.testing.assert_array_equal(est.estimate(feats), [1.0, -1.0])
    with pytest.raises(ValueError, match=r"head must be w \(2, 80\)"):
        est.set_head(np.zeros((2, 79)), b)
    # The model's own head is untouched by an estimator's swap.
    np.testing.assert_array_equal(frozen_models[0].head_w, w)


def test_runtime_never_imports_torch(tmp_path: Path) -> None:
    """What the controller and adaptation processes import, in a fresh interpreter."""
    code = textwrap.dedent(
        f"""
        import sys
        import numpy as np
        from controller.adaptation.adapter import SideAdapter
        from controller.core.config import AdaptationConfig
        from controller.estimator.frozen import load_frozen_models, stream_features
        from controller.estimator.runtime import StreamingEstimator
        models = load_frozen_models({str(MODELS)!r})
        est = [StreamingEstimator(m) for m in models]
        for i in range(150):
            for e in est:
                f = e.push(10.0 + np.sin(i / 10), 5.0)
        SideAdapter(AdaptationConfig(), *models[0].head(), "no_replay")
        stream_features(models[1], np.zeros((120, 2)), 1)
        print(sorted(m for m in sys.modules if m == "torch" or m.startswith("torch.")))
        """
    )
    env = {"PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_export_round_trip_of_a_fresh_model(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = tcn.TCN(EstimatorConfig(channels=16)).eval()
    model.save(tmp_path / "left.pt")
    torch.manual_seed(2)
    tcn.TCN(EstimatorConfig(channels=16)).eval().save(tmp_path / "right.pt")
    paths = export_frozen_models(tmp_path, tmp_path / "out")
    assert [p.name for p in paths] == ["left.npz", "right.npz"]
    left = frozen.load_frozen(tmp_path / "out" / "left.npz")
    assert left.channels == 16
    assert left.meta["source_sha256"] == frozen.file_sha256(tmp_path / "left.pt")
    rng = np.random.default_rng(0)
    hip = np.cumsum(rng.normal(0, 1.0, size=(180, 2)), axis=0) + 10
    np.testing.assert_allclose(
        frozen.stream_features(left, hip, 0)[100:],
        torch_f64_features(model, hip, 0),
        atol=1e-9,
    )
    # Exporting from a folder without models says what it needs.
    with pytest.raises(FileNotFoundError, match=r"left\.pt, right\.pt"):
        export_frozen_models(tmp_path / "out")


def _tamper(src: Path, dst: Path, **changes: object) -> Path:
    with np.load(src) as z:
        blob = {k: z[k] for k in z.files}
    for key, value in changes.items():
        key = key.replace("__", ".")
        if value is None:
            blob.pop(key)
        else:
            blob[key] = np.asarray(value)
    np.savez(dst, **blob)  # type: ignore[arg-type]
    return dst


def test_bad_model_files_are_refused_by_name(tmp_path: Path) -> None:
    src = MODELS / "left.npz"
    with pytest.raises(frozen.FrozenModelError, match=r"no exported model.*controller\.estimator"):
        frozen.load_frozen(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(frozen.FrozenModelError, match="not a readable"):
        frozen.load_frozen(tmp_path / "junk.npz")
    bad = _tamper(src, tmp_path / "a.npz", convs__2__weight=np.zeros((80, 80, 3)))
    with pytest.raises(frozen.FrozenModelError, match=r"'convs.2.weight' has shape \(80, 80, 3\)"):
        frozen.load_frozen(bad)
    bad = _tamper(src, tmp_path / "b.npz", head__bias=None)
    with pytest.raises(frozen.FrozenModelError, match=r"'head.bias' missing"):
        frozen.load_frozen(bad)
    bad = _tamper(src, tmp_path / "c.npz", head__bias=np.array([np.nan, 0.0], dtype=np.float32))
    with pytest.raises(frozen.FrozenModelError, match="non-finite"):
        frozen.load_frozen(bad)
    bad = _tamper(src, tmp_path / "d.npz", format="something-else/9")
    with pytest.raises(frozen.FrozenModelError, match="format 'something-else/9'"):
        frozen.load_frozen(bad)
    bad = _tamper(src, tmp_path / "e.npz", extra=np.zeros(3))
    with pytest.raises(frozen.FrozenModelError, match=r"unexpected arrays \['extra'\]"):
        frozen.load_frozen(bad)
    with pytest.raises(frozen.FrozenModelError, match=r"estimator.channels is 80 .* but 64"):
        frozen.load_frozen(src, expect=EstimatorConfig(channels=64))
    cfg = json.loads(str(np.load(src)["config"]))
    cfg.pop("kernel_size")
    bad = _tamper(src, tmp_path / "f.npz", config=json.dumps(cfg))
    with pytest.raises(frozen.FrozenModelError, match="config must give kernel_size"):
        frozen.load_frozen(bad)


def test_bad_recordings_and_models_are_refused(frozen_models: list[frozen.FrozenTCN]) -> None:
    with pytest.raises(ValueError, match=r"hip_deg must be \(samples, 2\)"):
        frozen.stream_features(frozen_models[0], np.zeros((200, 3)), 0)
    with pytest.raises(ValueError, match="side must be 0 .* or 1"):
        frozen.stream_features(frozen_models[0], np.zeros((200, 2)), 2)
    short = frozen.stream_features(frozen_models[0], np.zeros((50, 2)), 0)
    assert short.shape == (50, 80) and np.all(np.isnan(short))
    with pytest.raises(TypeError, match="expected a FrozenTCN"):
        runtime.StreamingEstimator("left.pt")


def test_onnx_backend_matches_numpy_to_float32_rounding(
    frozen_models: list[frozen.FrozenTCN], walk: gait.GaitRecording
) -> None:
    from controller.estimator import onnx_backend

    if not onnx_backend.available():
        pytest.skip("onnx / onnxruntime not installed (optional extra 'onnx')")
    fm = frozen_models[0]
    batch = frozen.stream_features(fm, walk.hip_deg, 0)
    est = onnx_backend.OnnxWindowEstimator(fm)
    worst = 0.0
    for i in range(400):
        feats = est.push(walk.hip_deg[i, 0], walk.hip_deg[i, 1])
        assert est.ready == (i >= fm.rf - 1)
        if est.ready:
            worst = max(worst, float(np.max(np.abs(feats - batch[i]))))
    assert worst < 1e-5
    np.testing.assert_allclose(est.estimate(feats), frozen.estimate(fm, batch[399]), atol=1e-5)
