"""The frozen TCN blocks and head as plain arrays: load and run them without torch.

Training (:mod:`controller.research.training`) saves each side's model twice: ``left.pt`` /
``right.pt`` for torch, and ``left.npz`` / ``right.npz`` written by
:func:`controller.estimator.tcn.TCN.freeze` + :meth:`FrozenTCN.save`. The ``.npz`` holds
the state dict's arrays under their torch names and shapes (float32, bit for bit what
torch holds), the :class:`~controller.core.config.EstimatorConfig` as JSON and the SHA-256 of
the ``.pt`` it came from. The controller and adaptation processes load only the ``.npz``
(:func:`load_frozen_models`), so they never import torch: the paper likewise runs the
frozen blocks outside the training framework (TensorRT on a Jetson Orin Nano).

Arithmetic is float64 on the float32 weights. The valid-padding network
(:mod:`controller.estimator.tcn`) makes every way of evaluating it - :func:`stream_features`
over a recording, :class:`~controller.estimator.runtime.StreamingEstimator` one tick at
a time, torch in float64 - the same sums; they agree to rounding (tests: 1e-9). Against
torch's own float32 evaluation they differ only by float32 rounding (tests: 1e-5 on
features, 1e-6 on the estimate).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.config import EstimatorConfig
from controller.estimator.phase import receptive_field_of, side_inputs

FloatArray = NDArray[np.float64]
SIDES = ("left", "right")
FORMAT = "hipexo-frozen-tcn/1"


class FrozenModelError(ValueError):
    """An exported model file is missing, malformed or does not fit the configuration."""


@dataclass(frozen=True, eq=False)
class FrozenTCN:
    """One side's estimator: dilated causal conv blocks (frozen) and a linear head.

    ``conv_w[i]`` is (C_out, C_in, k) as in ``torch.nn.Conv1d``: tap ``j`` multiplies
    the input ``(k - 1 - j) * d`` samples back. ``proj`` (C, 2) maps the two inputs onto
    the first block's residual path; ``head_w`` (2, C), ``head_b`` (2,) give (cos φ, sin φ).
    """

    kernel_size: int
    dilations: tuple[int, ...]
    input_offset_deg: float
    input_scale_deg: float
    conv_w: tuple[FloatArray, ...]
    conv_b: tuple[FloatArray, ...]
    proj: FloatArray
    head_w: FloatArray
    head_b: FloatArray
    window_s: float = 1.0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def rf(self) -> int:
        """Receptive field in samples (101: the 1 s window at 100 Hz)."""
        return receptive_field_of(self.kernel_size, self.dilations)

    @property
    def channels(self) -> int:
        return int(self.proj.shape[0])

    @property
    def config(self) -> EstimatorConfig:
        return EstimatorConfig(
            window_s=self.window_s,
            kernel_size=self.kernel_size,
            channels=self.channels,
            dilations=self.dilations,
            input_offset_deg=self.input_offset_deg,
            input_scale_deg=self.input_scale_deg,
        )

    def head(self) -> tuple[FloatArray, FloatArray]:
        """The baseline head's weight (2, C) and bias (2,), float64 copies to adapt."""
        return self.head_w.copy(), self.head_b.copy()

    # --- arrays <-> model -----------------------------------------------------------
    @classmethod
    def from_arrays(
        cls,
        config: Mapping[str, Any],
        arrays: Mapping[str, NDArray[Any]],
        meta: Mapping[str, Any] | None = None,
        source: str = "model",
    ) -> FrozenTCN:
        """Build from an EstimatorConfig dict and the torch state dict's arrays."""
        try:
            dilations = tuple(int(d) for d in config["dilations"])
            k = int(config["kernel_size"])
            channels = int(config["channels"])
            offset = float(config["input_offset_deg"])
            scale = float(config["input_scale_deg"])
            window_s = float(config.get("window_s", 1.0))
        except (KeyError, TypeError, ValueError) as exc:
            raise FrozenModelError(
                f"{source}: config must give kernel_size, channels, dilations, "
                f"input_offset_deg and input_scale_deg ({exc!r})"
            ) from exc

        def get(name: str, shape: tuple[int, ...]) -> FloatArray:
            if name not in arrays:
                raise FrozenModelError(f"{source}: array {name!r} missing (has {sorted(arrays)})")
            a = np.asarray(arrays[name])
            if a.shape != shape:
                raise FrozenModelError(f"{source}: {name!r} has shape {a.shape}, expected {shape}")
            if not np.all(np.isfinite(a)):
                raise FrozenModelError(f"{source}: {name!r} holds non-finite values")
            return np.asarray(a, dtype=np.float64)

        conv_w, conv_b = [], []
        for i in range(len(dilations)):
            c_in = 2 if i == 0 else channels
            conv_w.append(get(f"convs.{i}.weight", (channels, c_in, k)))
            conv_b.append(get(f"convs.{i}.bias", (channels,)))
        known = {f"convs.{i}.{p}" for i in range(len(dilations)) for p in ("weight", "bias")}
        known |= {"input_proj.weight", "head.weight", "head.bias"}
        extra = set(arrays) - known
        if extra:
            raise FrozenModelError(f"{source}: unexpected arrays {sorted(extra)}")
        return cls(
            kernel_size=k,
            dilations=dilations,
            input_offset_deg=offset,
            input_scale_deg=scale,
            conv_w=tuple(conv_w),
            conv_b=tuple(conv_b),
            proj=get("input_proj.weight", (channels, 2, 1))[:, :, 0].copy(),
            head_w=get("head.weight", (2, channels)),
            head_b=get("head.bias", (2,)),
            window_s=window_s,
            meta=dict(meta or {}),
        )

    def arrays(self) -> dict[str, NDArray[np.float32]]:
        """The torch state dict's names and shapes, float32 (what torch holds)."""
        out: dict[str, NDArray[np.float32]] = {}
        for i, (w, b) in enumerate(zip(self.conv_w, self.conv_b, strict=True)):
            out[f"convs.{i}.weight"] = w.astype(np.float32)
            out[f"convs.{i}.bias"] = b.astype(np.float32)
        out["input_proj.weight"] = self.proj[:, :, None].astype(np.float32)
        out["head.weight"] = self.head_w.astype(np.float32)
        out["head.bias"] = self.head_b.astype(np.float32)
        return out

    # --- persistence ----------------------------------------------------------------
    def save(self, path: Path) -> Path:
        path = Path(path)
        blob: dict[str, Any] = dict(self.arrays())
        blob["format"] = np.array(FORMAT)
        blob["config"] = np.array(json.dumps(asdict(self.config), sort_keys=True))
        blob["meta"] = np.array(json.dumps(self.meta, sort_keys=True))
        with path.open("wb") as fh:
            np.savez_compressed(fh, **blob)
        return path

    @classmethod
    def load(cls, path: Path, expect: EstimatorConfig | None = None) -> FrozenTCN:
        """Load an exported model; ``expect`` (the run's config) must match it field by field."""
        path = Path(path)
        if not path.is_file():
            raise FrozenModelError(
                f"{path}: no exported model; write it from the .pt with "
                f"`python -m controller.estimator.export {path.parent}`"
            )
        try:
            with np.load(path, allow_pickle=False) as z:
                blob = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise FrozenModelError(f"{path}: not a readable .npz ({exc})") from exc
        fmt = str(blob.pop("format", ""))
        if fmt != FORMAT:
            raise FrozenModelError(f"{path}: format {fmt!r}, this version reads {FORMAT!r}")
        try:
            config = json.loads(str(blob.pop("config")))
            meta = json.loads(str(blob.pop("meta", "{}")))
        except (KeyError, json.JSONDecodeError) as exc:
            raise FrozenModelError(f"{path}: config/meta entries missing or not JSON") from exc
        model = cls.from_arrays(config, blob, meta, source=str(path))
        if expect is not None:
            have = asdict(model.config)
            for key, want in asdict(expect).items():
                if have[key] != want:
                    raise FrozenModelError(
                        f"{path}: estimator.{key} is {have[key]!r} in the model "
                        f"but {want!r} in the configuration"
                    )
        return model


def load_frozen(path: Path, expect: EstimatorConfig | None = None) -> FrozenTCN:
    return FrozenTCN.load(path, expect)


def load_frozen_models(
    models_dir: Path | str, expect: EstimatorConfig | None = None
) -> list[FrozenTCN]:
    """Both sides' exported models, ``[left, right]``, from ``models_dir/{left,right}.npz``."""
    return [FrozenTCN.load(Path(models_dir) / f"{s}.npz", expect) for s in SIDES]


def as_frozen(model: object) -> FrozenTCN:
    """A :class:`FrozenTCN` as is, or a torch TCN frozen (only then is torch involved)."""
    if isinstance(model, FrozenTCN):
        return model
    freeze = getattr(model, "freeze", None)
    if callable(freeze):
        frozen = freeze()
        if isinstance(frozen, FrozenTCN):
            return frozen
    raise TypeError(
        f"expected a FrozenTCN (controller.estimator.frozen.load_frozen) "
        f"or a torch TCN, got {type(model).__name__}"
    )


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# --- evaluation ---------------------------------------------------------------------
def tap_major(w: FloatArray) -> FloatArray:
    """(C_out, C_in, k) -> (C_out, k * C_in), oldest tap first, for stacked inputs."""
    return np.ascontiguousarray(w.transpose(0, 2, 1).reshape(w.shape[0], -1))


def normalise(model: FrozenTCN, hip_deg: FloatArray) -> FloatArray:
    return (np.asarray(hip_deg, dtype=np.float64) - model.input_offset_deg) / model.input_scale_deg


def valid_features(
    model: FrozenTCN, x: FloatArray, w_flat: list[FloatArray] | None = None
) -> FloatArray:
    """(L, 2) normalised inputs -> (L - RF + 1, C) features (valid convolutions)."""
    k = model.kernel_size
    flat = w_flat if w_flat is not None else [tap_major(w) for w in model.conv_w]
    for layer, d in enumerate(model.dilations):
        crop = (k - 1) * d
        n_out = x.shape[0] - crop
        stacked = np.concatenate([x[j * d : j * d + n_out] for j in range(k)], axis=1)
        y = np.maximum(stacked @ flat[layer].T + model.conv_b[layer], 0.0)
        residual = x @ model.proj.T if layer == 0 else x
        x = y + residual[crop:]
    return x


def stream_features(model: FrozenTCN, hip_deg: FloatArray, side: int) -> FloatArray:
    """Features at every sample of a recording (N, 2) degrees, (N, C); NaN before the
    window fills. The NumPy twin of :func:`controller.estimator.tcn.stream_features`."""
    hip = np.asarray(hip_deg, dtype=np.float64)
    if hip.ndim != 2 or hip.shape[1] != 2:
        raise ValueError(f"hip_deg must be (samples, 2) degrees (left, right), got {hip.shape}")
    if side not in (0, 1):
        raise ValueError(f"side must be 0 (left) or 1 (right), got {side!r}")
    n = hip.shape[0]
    out = np.full((n, model.channels), np.nan)
    if n >= model.rf:
        out[model.rf - 1 :] = valid_features(model, normalise(model, side_inputs(hip, side)))
    return out


def estimate(model: FrozenTCN, features: FloatArray) -> FloatArray:
    """(…, C) features -> (…, 2) (cos φ, sin φ) with the baseline head."""
    return np.asarray(np.asarray(features) @ model.head_w.T + model.head_b)
