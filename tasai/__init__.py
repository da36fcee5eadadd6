"""tasai: autonomous triple-axis neutron spectroscopy of spin waves.

Plugins import from :mod:`tasai.api`, the public plugin API (``from tasai.api import hookimpl, BackendSpec``);
the hook marker and the spec records are re-exported here too (the same objects).
"""
from __future__ import annotations

import os as _os

# Small-matrix linear algebra is 10-60x slower with default BLAS threading on small machines.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_v, "1")

__version__ = "0.1.0"

from tasai.hookspecs import hookimpl, hookspec  # noqa: E402
from tasai.specs import (AuditorSpec, BackendSpec, DataReaderSpec, DiscoveryPolicySpec,  # noqa: E402
                         InstrumentDriverSpec, LLMProviderSpec, PluginSpec, RefinementPolicySpec, SequencerSpec)

__all__ = ["hookimpl", "hookspec", "PluginSpec", "BackendSpec", "DiscoveryPolicySpec", "RefinementPolicySpec",
           "SequencerSpec", "AuditorSpec", "LLMProviderSpec", "InstrumentDriverSpec", "DataReaderSpec",
           "__version__"]
