"""``python -m controller.estimator.export [MODELS_DIR]``: write ``left.npz`` and
``right.npz`` from ``left.pt`` and ``right.pt`` (default ``configs/models``), for the
torch-free runtime. ``hipexo train-baseline`` does this itself after training."""

from __future__ import annotations

import sys
from pathlib import Path

from controller.core.config import REPO_ROOT


def main(argv: list[str] | None = None) -> int:
    from controller.research.training import export_frozen_models

    args = sys.argv[1:] if argv is None else argv
    if len(args) > 1:
        print("usage: python -m controller.estimator.export [MODELS_DIR]", file=sys.stderr)
        return 2
    models_dir = Path(args[0]) if args else REPO_ROOT / "configs" / "models"
    try:
        paths = export_frozen_models(models_dir)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for p in paths:
        print(f"wrote {p} ({p.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
