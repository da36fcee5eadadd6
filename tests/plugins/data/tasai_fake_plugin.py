"""A third-party tasai plugin distribution used by the tests (installed via its own dist-info)."""
import json
import re

import numpy as np

from tasai import BackendSpec, DiscoveryPolicySpec, LLMProviderSpec, hookimpl
from tasai.physics.backend import ForwardModel, Modes
from tasai.planning.policy import DiscoveryPolicy, Proposal
from tasai.planning.providers import Provider


class FlatBand(ForwardModel):
    name = "flat"
    param_names = ("E0",)
    conventions = "a dispersionless mode at E0 with unit weight"

    def modes(self, params, hkl):
        n = len(hkl)
        return Modes(np.full((n, 1), float(params["E0"])), np.ones((n, 1)))


class Centre(DiscoveryPolicy):
    name = "centre_first"

    def suggest(self, ctx, n):
        c = ctx.candidates
        mid_h, mid_e = np.mean(ctx.cut.h_range), np.mean(ctx.cut.e_range)
        order = np.argsort((c.H - mid_h) ** 2 + ((c.E - mid_e) / 10) ** 2)
        return [Proposal(H=float(c.H[i]), E=float(c.E[i]), hkl=tuple(c.hkl[i]), phase="discovery",
                         policy=self.name) for i in order[:n]]


@hookimpl
def tasai_forward_backends():
    yield BackendSpec(name="fake_flat", factory=lambda model, **kw: FlatBand(), summary="Flat band (test plugin)",
                      models=("flat",))


@hookimpl
def tasai_discovery_policies():
    yield DiscoveryPolicySpec(name="centre_first", factory=lambda **kw: Centre(), summary="Centre first (test plugin)")


class SiteRules(Provider):
    """A facility's own 'model' behind the committee's provider interface: it answers every prompt with
    physics mode and the first menu row it was shown (menu rows read 'Dxx | family | ...')."""
    name = "site_rules"

    def __init__(self, model="rules-v1", timeout=120.0, **_):
        super().__init__(model, timeout=timeout)

    def _complete(self, prompt, *, system, timeout):
        ids = re.findall(r"^(D\d{2}) \| ", prompt, flags=re.M)
        return json.dumps({"mode": "physics", "inject_ids": ids[:1],
                           "reason": f"{ids[0] if ids else 'nothing'} is the planner's top row"}), {}


@hookimpl
def tasai_llm_providers():
    yield LLMProviderSpec(name="site_rules", factory=SiteRules, summary="On-site rule-based stand-in (test plugin)")

