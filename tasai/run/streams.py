"""The independent random streams of one run.

Every generator of a run derives from one :class:`numpy.random.SeedSequence` built from the run seed, and
:meth:`~numpy.random.SeedSequence.spawn` gives each consumer its own child:

=============  ====================================================================================
child          used by
=============  ====================================================================================
``noise``      the simulated instrument's counting noise (request ``seq`` draws from the ``seq``-th
               child of this child, so a replayed or resent request reproduces its counts)
``planner``    the controller's generator handed to policies and sequencers (``LoopContext.rng``)
``inference``  the inference engine (multi-start draws, MCMC)
``scenario``   a benchmark's own draws (scenario sets, diagnostics)
=============  ====================================================================================

Why not ``default_rng([seed, k])``: ``default_rng(s)`` and ``default_rng([s, 0])`` are the *same* stream
(a SeedSequence pads its entropy with zeros), so integer-list keys that share a prefix collide - the
planner's ``default_rng(seed)`` was the noise of measurement 0.  Spawned children carry their index in the
``spawn_key``, which is hashed apart from the entropy, so no child equals the root, a sibling or any plain
integer-list seed a caller would write.  No stream is ever the bare run seed.

Extra keys (``planner_rng(stream)``) spawn one level further, e.g. one planner stream per benchmark policy
on the same noise.
"""
from __future__ import annotations

import numpy as np

#: the children of a run's SeedSequence, in spawn order (never reorder: the index is the stream)
CHILDREN = ("noise", "planner", "inference", "scenario")


def _child_seq(parent: np.random.SeedSequence, key: int) -> np.random.SeedSequence:
    """The ``key``-th spawned child of ``parent`` (what ``parent.spawn(key + 1)[key]`` returns), without
    spawning the ones before it."""
    if int(key) < 0:
        raise ValueError(f"stream keys must be >= 0, got {key}")
    return np.random.SeedSequence(parent.entropy, spawn_key=tuple(parent.spawn_key) + (int(key),),
                                  pool_size=parent.pool_size)


class RunStreams:
    """The SeedSequence of one run and its spawned children (see the module doc)."""

    def __init__(self, seed: int):
        if isinstance(seed, (bool, np.bool_)) or int(seed) != seed or int(seed) < 0:
            raise ValueError(f"run seed must be an integer >= 0, got {seed!r}")
        self.seed = int(seed)
        self.root = np.random.SeedSequence(self.seed)
        self.children = dict(zip(CHILDREN, self.root.spawn(len(CHILDREN))))

    def seq(self, name: str, *keys: int) -> np.random.SeedSequence:
        """The child ``name`` (one of :data:`CHILDREN`), spawned further by ``keys``."""
        if name not in self.children:
            raise ValueError(f"unknown stream {name!r}; streams are {list(CHILDREN)}")
        s = self.children[name]
        for k in keys:
            s = _child_seq(s, k)
        return s

    def rng(self, name: str, *keys: int) -> np.random.Generator:
        return np.random.default_rng(self.seq(name, *keys))

    def noise_rng(self, seq: int) -> np.random.Generator:
        """The counting noise of request ``seq``."""
        return self.rng("noise", seq)

    def planner_rng(self, *keys: int) -> np.random.Generator:
        return self.rng("planner", *keys)

    def inference_rng(self, *keys: int) -> np.random.Generator:
        return self.rng("inference", *keys)

    def scenario_rng(self, *keys: int) -> np.random.Generator:
        return self.rng("scenario", *keys)
