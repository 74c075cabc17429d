"""Replay strategies: how each adaptation method stores past data and chooses what to
replay. The registry here is the one list of methods: the config, the CLI, the
evaluation and the sweep take their choices from :data:`METHODS`.

Every method shares :class:`controller.adaptation.adapter.SideAdapter`'s update (label, train,
gate, snapshot); a strategy only decides

- :meth:`ReplayStrategy.store`: where the current two cycles go (a bin, a reservoir, or
  nowhere) and the bin key they got;
- :meth:`ReplayStrategy.select`: which stored samples an update replays;
- :meth:`ReplayStrategy.copies`: how many copies of the current data the training set
  holds;
- :meth:`ReplayStrategy.gate_served`: whether, for the stability-plasticity gate, the
  stored data of the current cycles is served already;
- :meth:`ReplayStrategy.buffered`: how many samples it holds (``UpdateResult.bins``);
- :meth:`ReplayStrategy.fit`: how the head learns from the current and replayed data
  (Adam for the paper's methods; a closed-form solve for ``manifold_ridge``).

The registry imports no numpy (the CLI builds its help from it); the strategies use
it where they compute. A strategy keeps no state of its own: the buffers (``bins``, ``reservoir``,
``task_seen``), the random generator and the ranking live on the adapter, so a snapshot
holds every method's state in one format.

**Adding a method** is one module in this package: a :class:`ReplayStrategy` subclass
decorated with :func:`register`, with its ``name`` and the next free ``seed_index``
(the package imports every module in it). ``seed_index`` seeds the adapter's random
generator (``[seed, side, seed_index]``), so it is fixed for good once results exist:
the methods before the registry were seeded by their place in a tuple, and their
indices are those places (no_replay 0, manifold_replay 1, random_replay 2,
task_label_replay 3, no_replay_matched 4, oracle_replay 5; later: manifold_ridge 6).
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, Final, TypeVar

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from controller.adaptation.adapter import SideAdapter

    FloatArray = NDArray[np.float64]


@dataclass
class Sample:
    """Two gait cycles ready for training: features, labels and manifold position."""

    features: NDArray[np.float32]  # (n, C)
    phase_pct: FloatArray  # (n,)
    latent: FloatArray  # (3,)
    task: str = ""  # ground-truth context; used only by task_label_replay and reports

    @property
    def targets(self) -> FloatArray:
        from controller.estimator.phase import cos_sin_from_phase

        return cos_sin_from_phase(self.phase_pct)


@dataclass
class Bin:
    key: str
    sample: Sample
    opened_at: int
    replaced_at: int
    rmse_pct: float = float("nan")
    replays: int = 0


class ReplayStrategy:
    """One adaptation method's replay (module docstring). The defaults are manifold
    replay's binning: a bin per grid key, opened once ``binning_after_updates``
    adaptations have run."""

    #: The method's name: config ``adaptation.method``, ``--methods``, results.
    name: ClassVar[str]
    #: Seeds the adapter's random generator; never changes once results exist.
    seed_index: ClassVar[int]
    #: Whether its bins keep sufficient statistics (``SideAdapter.stats``) in place of
    #: raw samples.
    statistics: ClassVar[bool] = False

    def key(self, ad: SideAdapter, sample: Sample) -> str:
        """The bin the sample belongs in."""
        return ad.grid_key(sample)

    def store(self, ad: SideAdapter, sample: Sample) -> str | None:
        """Store the current cycles; the key of the bin that now holds them, if any."""
        if ad.n_adapt < ad.cfg.binning_after_updates:
            return None
        key = self.key(ad, sample)
        ad.put_bin(key, sample)
        return key

    def select(self, ad: SideAdapter, current_key: str | None, task: str) -> list[Bin]:
        """The stored samples this update replays (``replay_k`` > 0)."""
        return []

    def copies(self, ad: SideAdapter, replayed: int) -> int:
        """Copies of the current cycles in the training set, beside ``replayed`` samples."""
        return 1

    def gate_served(self, ad: SideAdapter, sample: Sample) -> bool:
        """The gate's second condition: the current cycles' stored data is served too
        (their error is below the floor already when this is asked)."""
        known = ad.bins.get(self.key(ad, sample))
        return known is not None and known.rmse_pct < ad.cfg.gate_floor_pct

    def buffered(self, ad: SideAdapter) -> int:
        """Samples held for replay."""
        return len(ad.bins)

    def fit(
        self, ad: SideAdapter, sample: Sample, key: str | None, replay: list[Bin]
    ) -> tuple[float, int]:
        """Train the head on the current cycles (``copies`` of them) and ``replay``;
        (loss, training samples). The paper's: one Adam pass (``SideAdapter.train_adam``)."""
        return ad.train_adam(sample, replay, self.copies(ad, len(replay)))


#: Method name -> strategy class, in ``seed_index`` order once the package is imported.
REPLAY_METHODS: Final[dict[str, type[ReplayStrategy]]] = {}

S = TypeVar("S", bound=type[ReplayStrategy])


def register(cls: S) -> S:
    """Class decorator: add a strategy to :data:`REPLAY_METHODS` (names and seed
    indices unique)."""
    taken = {c.seed_index: n for n, c in REPLAY_METHODS.items()}
    if cls.name in REPLAY_METHODS:
        raise ValueError(f"replay method {cls.name!r} is registered twice")
    if cls.seed_index in taken:
        raise ValueError(
            f"replay method {cls.name!r}: seed_index {cls.seed_index} is "
            f"{taken[cls.seed_index]!r}'s"
        )
    REPLAY_METHODS[cls.name] = cls
    return cls


def strategy(name: str) -> ReplayStrategy:
    """The strategy of a method; ValueError naming the methods for an unknown one."""
    try:
        return REPLAY_METHODS[name]()
    except KeyError:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {name!r}") from None


for _module in sorted(m.name for m in pkgutil.iter_modules(__path__)):
    importlib.import_module(f"{__name__}.{_module}")
_ordered = sorted(REPLAY_METHODS.values(), key=lambda c: c.seed_index)
REPLAY_METHODS.clear()
REPLAY_METHODS.update((c.name, c) for c in _ordered)

#: The method names, in ``seed_index`` order: every list of choices.
METHODS: Final[tuple[str, ...]] = tuple(REPLAY_METHODS)
