"""Forward backend ``chain``: the ferromagnetic Heisenberg chain along a* with an easy-axis gap.

    H = -J sum_i S_i . S_{i+1} - D sum_i (S_i^z)^2

Linear spin-wave theory gives one mode per point, with the chain along a* (only h matters):

    E(h) = Delta + 2 J S (1 - cos(2 pi h)),    weight S / 2

Conventions (stated for `tasai plugins --json`): J > 0 is ferromagnetic; ``Delta`` is the spin-wave gap
in meV, so the single-ion D enters as Delta = D (2S - 1) and is not a separate parameter.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import BackendSpec, ConfigError, ForwardModel, Modes, as_hkl, did_you_mean, hookimpl


class ChainOptions(BaseModel):
    """``backend_options`` of the chain backend (the kernel validates a config's table against this)."""
    model_config = ConfigDict(extra="forbid")
    spin: float = Field(default=0.5, gt=0, description="spin length S")


class FMChain(ForwardModel):
    name = "fm_chain"
    param_names = ("J", "Delta")
    conventions = "J > 0 ferromagnetic; Delta = D(2S-1) is the gap (meV)"

    def __init__(self, spin: float = 0.5):
        self.spin = float(spin)

    def modes(self, params: Mapping[str, float], hkl) -> Modes:
        p = self.check_params(params)
        h = as_hkl(hkl)[:, 0]                       # (N,) in r.l.u.
        energy = p["Delta"] + 2.0 * p["J"] * self.spin * (1.0 - np.cos(2.0 * np.pi * h))
        weight = np.full_like(energy, self.spin / 2.0)
        return Modes(energies=energy[:, None], weights=weight[:, None])

    def mode_gradients(self, params, hkl, names=None, rel_step: float = 1e-5):
        """Analytic dE/dp and dW/dp (the kernel falls back to finite differences without this)."""
        h = as_hkl(hkl)[:, :1]
        out = {"J": (2.0 * self.spin * (1.0 - np.cos(2.0 * np.pi * h)), np.zeros_like(h)),
               "Delta": (np.ones_like(h), np.zeros_like(h))}
        return {n: out[n] for n in (names or self.param_names)}


MODELS = {"fm_chain": FMChain}


def make(model: str, spin: float = 0.5) -> ForwardModel:
    """The backend factory: ``factory(model, **backend_options)`` returns a ForwardModel."""
    if model not in MODELS:
        raise ConfigError("model", f"unknown chain model {model!r};{did_you_mean(model, MODELS)} choose one of "
                                   f"{sorted(MODELS)}", value=model)
    return MODELS[model](spin=spin)


@hookimpl
def tasai_forward_backends():
    yield BackendSpec(name="chain", factory=make, options=ChainOptions, models=tuple(MODELS),
                      summary="ferromagnetic Heisenberg chain with a gap (example plugin)")
