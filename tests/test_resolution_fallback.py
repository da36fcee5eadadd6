"""The linearised resolution form at a gapless mode's zone centre, and its sampled fallback
(``observation.resolution_fallback``, :func:`tasai.physics.resolution_convolution.curved_points`).

At the apex of a cone the group velocity at the point is zero, so the plain linearised form sees a sharp line at
omega = 0 and nothing at E > 0, while the magnons of the cone inside the Q ellipsoid give a broad hump: the replay
of HB-3 exp 813 (MnTe at (1, 0, 1)) drove its early fits to gamma = 5 meV there and the planner into that column."""
from __future__ import annotations

import numpy as np
import pytest

from tasai.config import InstrumentConfig, ObservationConfig
from tasai.physics import resolution_convolution as rc
from tasai.physics.backend import ForwardModel, Modes
from tasai.physics.observation import ObservationModel
from tasai.physics.tas import TASModel

GAMMA = 0.2
V = 60.0               # meV Å: the cone's velocity (MnTe near (1, 0, 1): 60-100 meV Å)
G = np.array([2.0, 0.0, 0.0])


class Cone(ForwardModel):
    """omega = V |Q - G| (Q in Å⁻¹ along a* of a cubic 2 pi cell: 1 r.l.u. = 1 Å⁻¹), unit weight (test-only)."""
    name = "cone"
    param_names = ("v",)

    def modes(self, params, hkl):
        q = np.linalg.norm(np.asarray(hkl, float) - G, axis=1)
        return Modes(params["v"] * q, np.ones(len(q)))

    def mode_q_gradients(self, params, hkl):
        """The analytic group velocity, 0 at the apex (as a closed-form backend's: two_sublattice at (1, 0, 1))."""
        d = np.asarray(hkl, float) - G
        q = np.linalg.norm(d, axis=1, keepdims=True)
        return (params["v"] * np.where(q > 0, d / np.where(q > 0, q, 1.0), 0.0))[:, None, :]


@pytest.fixture(scope="module")
def tas():
    cfg = InstrumentConfig(hcol=(48, 40, 40, 120), vcol=(120,) * 4, mono_mosaic=30, ana_mosaic=30,
                           sample_mosaic=30, mono_d=3.355, ana_d=3.355, limits={},
                           lattice=(2 * np.pi, 2 * np.pi, 2 * np.pi, 90.0, 90.0, 90.0))
    return TASModel(cfg)


def _obs(tas, fallback):
    o = ObservationConfig(resolution="linearised", linewidth=GAMMA, resolution_fallback=fallback)
    return ObservationModel(Cone(), o, instrument=tas)


def test_zone_centre_needs_the_sampled_form(tas):
    """At the apex and 0.01 Å⁻¹ off it (inside the ellipsoid) the fallback equals the sampled form, and the plain linearised one is
    off by far more than the 20 % these tests allow elsewhere (so the fallback is needed, not cosmetic)."""
    E = np.linspace(1.5, 8.0, 14)
    for dh in (0.0, 0.01):
        hkl = np.tile(G + [dh, 0.0, 0.0], (len(E), 1))
        k = rc.resolution_kernel(tas, hkl, E)
        ref = rc.sampled_spectrum(Cone(), {"v": V}, k, GAMMA)
        lin = rc.convolved_spectrum(Cone(), {"v": V}, k, "linearised", GAMMA)
        fb = rc.convolved_spectrum(Cone(), {"v": V}, k, "linearised", GAMMA, fallback=3.0)
        assert np.max(np.abs(lin - ref)) > 0.5 * ref.max()
        assert fb == pytest.approx(ref, rel=1e-9, abs=1e-12)
        # the same through the observation model (the config key)
        I = _obs(tas, 3.0).spectrum({"v": V}, hkl, E)
        assert I == pytest.approx(ref, rel=1e-9, abs=1e-12)


def test_far_from_the_apex_nothing_changes(tas):
    """Away from the cone's apex (0.3 Å⁻¹, the linearisation holds) no point is flagged: the fallback costs
    one backend call and returns the linearised numbers exactly."""
    E = np.linspace(12.0, 24.0, 13)
    hkl = np.tile(G + [0.3, 0.0, 0.0], (len(E), 1))
    k = rc.resolution_kernel(tas, hkl, E)
    m = Cone().modes({"v": V}, hkl)
    v = rc.mode_slopes(Cone(), {"v": V}, k, modes=m)
    assert not rc.curved_points(Cone(), {"v": V}, k, m, v, 3.0).any()
    lin = rc.convolved_spectrum(Cone(), {"v": V}, k, "linearised", GAMMA)
    assert rc.convolved_spectrum(Cone(), {"v": V}, k, "linearised", GAMMA, fallback=3.0) == pytest.approx(
        lin, rel=0, abs=0)
    near = rc.resolution_kernel(tas, np.tile(G, (len(E), 1)), E)
    mn = Cone().modes({"v": V}, near.hkl)
    assert rc.curved_points(Cone(), {"v": V}, near, mn, rc.mode_slopes(Cone(), {"v": V}, near, modes=mn), 3.0).all()


def test_walkers_of_a_convolved_model_are_each_evaluated_at_their_own_parameters(tas):
    """walker_chi2 (the global exploration and the vectorised MCMC) used to stack the walkers' modes into one
    spectrum call made with the *first* walker's parameters - the convolution re-evaluates the backend at those
    (group velocities, the sampled nodes), so every walker got walker 0's spectrum.  Each walker must equal its
    own intensity."""
    from tasai.inference import CandidateModel
    from tasai.inference.engine import walker_chi2
    from tasai.inference.likelihood import CountData
    E = np.linspace(2.0, 9.0, 15)
    hkl = np.tile(G + [0.01, 0.0, 0.0], (len(E), 1))
    for form, fb in (("sampled", None), ("linearised", 3.0)):
        obs = ObservationModel(Cone(), ObservationConfig(resolution=form, linewidth=GAMMA,
                                                         resolution_fallback=fb), instrument=tas)
        m = CandidateModel(name="cone", obs=obs, free=["v", "amplitude"], bounds={"v": (20.0, 120.0),
                                                                                    "amplitude": (0.5, 20.0)},
                           fixed={"background": 1.0})
        I = obs.intensity({"v": V, "amplitude": 5.0, "background": 1.0}, hkl, E)
        sigma = np.sqrt(np.maximum(I, 1.0))
        X = (hkl, E, I, sigma, np.zeros(len(E)), CountData.build(I, sigma))
        th = np.array([[30.0, 4.0], [V, 5.0], [110.0, 6.0]])
        got = walker_chi2(m, X)(th)
        ref = np.array([walker_chi2(m, X)(t[None])[0] for t in th])
        assert got == pytest.approx(ref, rel=1e-10)
        assert np.ptp(ref) > 1.0 and ref[1] == pytest.approx(0.0, abs=1e-9)
