"""Causal dilated TCN gait-phase estimator: frozen feature blocks plus a linear head.

One model per side. Input: both hip angles (ipsilateral first, then contralateral)
over the last 1 s at 100 Hz; output: (cos φ, sin φ) of that side's gait phase, the
Cartesian encoding that removes the 100 % -> 0 % jump at heel strike (Kang et al.
2021, RA-L 6:3491).

Architecture, and how the paper's contradictory description is resolved
-----------------------------------------------------------------------
The paper calls the network "a two-layer dilated convolutional architecture with a
kernel size of 5 and 80 channels per layer", later "five TCN blocks", and says the
blocks hold "18 times more parameters than the final linear layer". No single
network satisfies all three with a linear head on 80 features. We keep what the
estimator's function depends on:

- kernel 5 and 80 channels, as stated;
- five residual blocks ("five TCN blocks"), one causal dilated convolution each,
  dilations (1, 2, 4, 8, 10): the receptive field is 1 + 4 x 25 = 101 samples, exactly
  the 1 s window (both ends included). A network that saw more than the window would
  contradict the 1 s window; one that saw less would waste it. Convolutions are
  "valid" (no padding), so the streaming and the window evaluation compute exactly
  the same numbers;
- a linear head 80 -> 2 on the last time step, which is what online adaptation
  updates. Our blocks hold ~800x the head's parameters, not 18x; the 18x figure
  would need a head on ~900 features, which would contradict "80 channels".

Everything is configurable through :class:`controller.core.config.EstimatorConfig`;
:func:`controller.core.config.validate` insists the receptive field equals the window.

Ways to run it:
- :meth:`TCN.features` / :meth:`TCN.forward` on tensors, for training;
- :func:`stream_features`, a whole recording at once, for offline work;
- without torch, from the exported ``.npz`` (:meth:`TCN.freeze`,
  :mod:`controller.estimator.frozen`): :func:`controller.estimator.frozen.stream_features`
  and :class:`controller.estimator.runtime.StreamingEstimator`, one sample per tick.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from controller.core.config import EstimatorConfig
from controller.estimator.frozen import FrozenTCN
from controller.estimator.phase import (
    circular_error_pct,
    cos_sin_from_phase,
    phase_from_cos_sin,
    phase_rmse_pct,
    receptive_field_of,
    side_inputs,
    write_json,
)

__all__ = [
    "TCN",
    "circular_error_pct",
    "cos_sin_from_phase",
    "head_numpy",
    "phase_from_cos_sin",
    "phase_rmse_pct",
    "receptive_field",
    "side_inputs",
    "stream_features",
    "write_json",
]

FloatArray = NDArray[np.float64]


def receptive_field(cfg: EstimatorConfig) -> int:
    return receptive_field_of(cfg.kernel_size, cfg.dilations)


class TCN(nn.Module):
    """Valid-padding causal TCN; output t depends on inputs t-RF+1 .. t."""

    def __init__(self, cfg: EstimatorConfig, in_channels: int = 2) -> None:
        super().__init__()
        self.cfg = cfg
        self.rf = receptive_field(cfg)
        c = cfg.channels
        self.convs = nn.ModuleList()
        for i, d in enumerate(cfg.dilations):
            self.convs.append(
                nn.Conv1d(in_channels if i == 0 else c, c, cfg.kernel_size, dilation=d)
            )
        # Projects the 2 input channels onto the first block's residual path.
        self.input_proj = nn.Conv1d(in_channels, c, 1, bias=False)
        self.head = nn.Linear(c, 2)

    def normalise(self, hip_deg: torch.Tensor) -> torch.Tensor:
        return (hip_deg - self.cfg.input_offset_deg) / self.cfg.input_scale_deg

    def features(self, hip_deg: torch.Tensor) -> torch.Tensor:
        """(N, 2, L) degrees -> (N, L - RF + 1, C) frozen features."""
        x = self.normalise(hip_deg)
        for i, (conv, d) in enumerate(zip(self.convs, self.cfg.dilations, strict=True)):
            crop = (self.cfg.kernel_size - 1) * d
            residual = self.input_proj(x) if i == 0 else x
            x = torch.relu(conv(x)) + residual[..., crop:]
        return x.transpose(1, 2)

    def forward(self, hip_deg: torch.Tensor) -> torch.Tensor:
        """(N, 2, L) degrees -> (N, L - RF + 1, 2) (cos φ, sin φ) estimates."""
        out: torch.Tensor = self.head(self.features(hip_deg))
        return out

    # --- persistence -------------------------------------------------------------
    def save(self, path: Path, extra: dict[str, Any] | None = None) -> None:
        torch.save(
            {"config": asdict(self.cfg), "state": self.state_dict(), "extra": extra or {}}, path
        )

    def freeze(self, meta: dict[str, Any] | None = None) -> FrozenTCN:
        """The blocks and head as arrays, to run without torch (see ``frozen``)."""
        arrays = {k: v.detach().cpu().numpy() for k, v in self.state_dict().items()}
        return FrozenTCN.from_arrays(asdict(self.cfg), arrays, meta, source="TCN")

    @classmethod
    def load(cls, path: Path) -> TCN:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        raw = dict(blob["config"])
        raw["dilations"] = tuple(raw["dilations"])
        model = cls(EstimatorConfig(**raw))
        model.load_state_dict(blob["state"])
        model.eval()
        return model


@torch.no_grad()
def stream_features(model: TCN, hip_deg: FloatArray, side: int) -> FloatArray:
    """Features at every sample of a recording, (N, C); NaN before the window fills."""
    x = torch.as_tensor(side_inputs(hip_deg, side).T[None], dtype=torch.float32)
    n = hip_deg.shape[0]
    out = np.full((n, model.cfg.channels), np.nan)
    if n >= model.rf:
        out[model.rf - 1 :] = model.features(x)[0].numpy()
    return out


def head_numpy(model: TCN) -> tuple[FloatArray, FloatArray]:
    """The head's weight (2, C) and bias (2,) as float64 arrays."""
    return (
        model.head.weight.detach().double().numpy().copy(),
        model.head.bias.detach().double().numpy().copy(),
    )
