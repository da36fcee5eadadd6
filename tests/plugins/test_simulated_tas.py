"""The simulated TAS driver: truth with CN broadening, virtual clock, per-request RNG, idempotency, refusals."""
from __future__ import annotations

import numpy as np
import pytest

from tasai import BackendSpec, hookimpl
from tasai.physics.backend import ForwardModel, Modes
from tasai.config import InstrumentConfig, ObservationConfig, TruthConfig, WindowConfig
from tasai.errors import ConfigError, RequestRefused
from tasai.instrument import InstrumentDriver, Position
from tasai.messages import MeasurementRequest, Provenance
from tasai.physics.observation import ObservationModel
from tasai.plugins import Registry, get_plugin_manager
from tasai.physics.tas import TASModel


class Flat(ForwardModel):
    """One dispersionless mode at E0 with unit weight (test-only backend)."""
    name = "flat"
    param_names = ("E0",)

    def modes(self, params, hkl):
        n = len(hkl)
        return Modes(np.full(n, float(params["E0"])), np.ones(n))


class _TestBackends:
    @hookimpl
    def tasai_forward_backends(self):
        yield BackendSpec(name="testflat", factory=lambda model, **o: Flat(), summary="test flat mode", models=("flat",))


@pytest.fixture(scope="module")
def registry():
    pm = get_plugin_manager(load_entrypoints=False)
    pm.register(_TestBackends(), name="test_backends")
    return Registry(pm)


def _cfg(**kw):
    base = dict(truth=TruthConfig(backend="testflat", model="flat", params={"E0": 8.0, "amplitude": 50.0,
                                                                            "background": 0.5}),
                start=(0.5, 0.5, 0.0, 5.0))
    base.update(kw)
    return InstrumentConfig(**base)


def _req(i, h, E, t=60.0, seq=None, k=None, **kw):
    return MeasurementRequest(id=f"r{i}", seq=i if seq is None else seq, run_id="run", h=h, k=h if k is None else k,
                              l=0.0, E=E, count_time=t, provenance=Provenance(phase="grid", policy="test"), **kw)


def _driver(registry, cfg=None, **kw):
    spec = registry.get("instrument", "simulated_tas")
    return spec.factory(cfg or _cfg(), registry=registry, **kw)


def test_registered_and_interface(registry):
    d = _driver(registry, observation=ObservationConfig(), seed=3)
    assert isinstance(d, InstrumentDriver)
    assert isinstance(d.model, TASModel)
    assert d.position().as_tuple() == (0.5, 0.5, 0.0, 5.0)
    assert d.clock() == 0.0
    assert "truth" not in str(d.describe()) and "E0" not in str(d.describe())
    # the driver alone holds the truth: its instrument model (what a planner computes with) has none
    assert d.model.config.truth is None and d.config.truth is None


def test_truth_resolution_forms(registry):
    obs = ObservationConfig(linewidth=0.0, lineshape="gaussian")
    # the default: the simulated instrument sees the full 4-D resolution, whatever the planner assumes
    assert TruthConfig(model="flat", params={}).resolution == "sampled"
    assert _driver(registry, _cfg(), observation=obs)._obs.form == "sampled"
    d = _driver(registry, _cfg(truth=TruthConfig(backend="testflat", model="flat", resolution="sampled",
                                                 params={"E0": 8.0, "amplitude": 50.0, "background": 0.5})),
                observation=obs, seed=11)
    assert d._obs.form == "sampled" and d._obs.instrument is d.model
    pinned = _driver(registry, _cfg(truth=TruthConfig(backend="testflat", model="flat", resolution="projected",
                                                      params={"E0": 8.0, "amplitude": 50.0, "background": 0.5})),
                     observation=obs)
    assert pinned._obs.form == "projected"
    # an explicit truth.observation.resolution wins; kinematics = 'none' has no matrix: the observation's form
    over = _driver(registry, _cfg(truth=TruthConfig(backend="testflat", model="flat", params={"E0": 8.0},
                                                    observation={"resolution": "none"})), observation=obs)
    assert over._obs.form == "none"
    toy = _driver(registry, _cfg(kinematics="none", truth=TruthConfig(backend="testflat", model="flat",
                                                                       resolution="sampled", params={"E0": 8.0})),
                  observation=obs)
    assert toy._obs.form == "projected"
    # a flat mode: the full convolution is the projected Gaussian (to the quadrature's 0.5 %)
    hkl, E = np.array([[1.0, 1.0, 0.0]] * 3), np.array([7.0, 8.0, 9.0])
    assert d._truth(hkl, E) == pytest.approx(pinned._truth(hkl, E), rel=5e-3)


def test_truth_uses_cn_projected_width_and_counts_are_poisson(registry):
    obs = ObservationConfig(linewidth=0.0, lineshape="gaussian")
    cfg = _cfg(truth=TruthConfig(backend="testflat", model="flat", resolution="projected",
                                 params={"E0": 8.0, "amplitude": 50.0, "background": 0.5}))
    d = _driver(registry, cfg, observation=obs, seed=11)
    m = d.measure(_req(0, 1.0, 8.0, t=100.0))
    tas = TASModel(cfg)
    sig = tas.sigma_e(np.array([[1.0, 1.0, 0]]), [8.0])[0]
    assert 0.3 < sig < 1.5
    I_true = 0.5 + 50.0 / (sig * np.sqrt(2 * np.pi))
    # same generator as the driver documents: the seq-th child of the run seed's noise stream
    from tasai.run.streams import RunStreams
    exp_counts = RunStreams(11).noise_rng(0).poisson(I_true * 100.0)
    assert m.counts == exp_counts
    assert m.intensity == pytest.approx(exp_counts / 100.0)
    assert m.sigma == pytest.approx(np.sqrt(exp_counts) / 100.0)
    assert m.angles is not None and set(m.angles) == {"a1", "a2", "a3", "a4", "a5", "a6"}
    # resolution "none" (and the truth following the observation): no broadening, a sharp Gaussian of min_sigma_e
    cfg = _cfg(truth=cfg.truth.model_copy(update={"resolution": "observation"}))
    d2 = _driver(registry, cfg, observation=ObservationConfig(resolution="none", lineshape="gaussian",
                                                              min_sigma_e=0.05), seed=11)
    m2 = d2.measure(_req(0, 1.0, 8.0, t=100.0))
    assert m2.intensity > 3 * m.intensity


def test_statistics_over_many_requests(registry):
    d = _driver(registry, observation=ObservationConfig(), seed=5)
    vals = np.array([d.measure(_req(i, 1.0, 3.0, t=10.0)).counts for i in range(400)])
    obsm = ObservationModel(Flat(), ObservationConfig())
    tas = d.model
    hkl, E = np.array([[1.0, 1.0, 0]]), np.array([3.0])
    lam = 10.0 * obsm.intensity({"E0": 8.0, "amplitude": 50.0, "background": 0.5}, hkl, E, tas.sigma_e(hkl, E))[0]
    assert vals.mean() == pytest.approx(lam, rel=0.1)
    assert vals.var() == pytest.approx(lam, rel=0.3)


def test_clock_position_and_move_time(registry):
    d = _driver(registry, seed=0)
    m1 = d.measure(_req(0, 0.8, 5.0, t=30.0))
    assert m1.move_time == pytest.approx(0.3 / 0.12 + 3.0)
    assert m1.started_at == 0.0 and m1.finished_at == pytest.approx(m1.move_time + 30.0)
    m2 = d.measure(_req(1, 0.8, 9.0, t=20.0))
    assert m2.move_time == pytest.approx(2.0 + 3.0)
    assert m2.started_at == pytest.approx(m1.finished_at)
    assert d.clock() == pytest.approx(m2.finished_at)
    assert d.position().as_tuple() == (0.8, 0.8, 0.0, 9.0)


def test_idempotent_by_id_and_resume_reproduces(registry):
    d = _driver(registry, seed=9)
    reqs = [_req(i, 0.6 + 0.1 * i, 4.0 + i, t=20.0) for i in range(4)]
    ms = [d.measure(r) for r in reqs]
    clock = d.clock()
    again = d.measure(reqs[1])
    assert again == ms[1] and d.clock() == clock  # no new count, nothing moves
    with pytest.raises(RequestRefused, match="already measured"):
        d.measure(_req(1, 1.5, 4.0, t=20.0))
    # resume after the second measurement: a fresh driver synced to the log repeats the same counts
    d2 = _driver(registry, seed=9)
    d2.sync(Position(ms[1].h, ms[1].k, ms[1].l, ms[1].E), ms[1].finished_at, {m.request_id: m for m in ms[:2]})
    assert d2.measure(reqs[0]) == ms[0]
    for r, m in zip(reqs[2:], ms[2:]):
        assert d2.measure(r) == m
    assert d2.clock() == pytest.approx(clock)
    # the option seed overrides the run seed
    d3 = _driver(registry, _cfg(options={"seed": 9}), seed=1)
    assert d3.measure(reqs[0]).counts == ms[0].counts


def test_refusals_move_nothing_and_name_the_limit(registry):
    w = WindowConfig(h_min=0.5, h_max=1.7, e_min=0.5, e_max=30.0)
    d = _driver(registry, window=w)
    cases = [(_req(0, 0.1, 10.0), "H=0.1 outside the window"),
             (_req(1, 1.0, 40.0), "outside the window"),
             (_req(2, 1.0, 5.0, t=5000.0), "count_time=5000 s outside count_time_limits [0.1, 3600]"),
             (_req(3, 1.0, 5.0, k=0.7), "off the cut")]
    d_free = _driver(registry)
    free = [(_req(4, 0.1, 10.0), "scattering triangle does not close"),
            (_req(5, 2.4, 5.0), "A4="),
            (_req(6, 1.0, 70.0), "e_limits")]
    for drv, items in ((d, cases), (d_free, free)):
        for r, why in items:
            with pytest.raises(RequestRefused, match=why.replace("[", r"\[").replace("]", r"\]")) as ei:
                drv.measure(r)
            assert ei.value.request_id == r.id
            assert drv.clock() == 0.0 and drv.position().as_tuple() == (0.5, 0.5, 0.0, 5.0)
    # a refused id was not stored: a valid request with a fresh id still counts
    assert d_free.measure(_req(7, 1.0, 5.0)).counts >= 0


def test_kinematics_none_keeps_window_and_time_checks(registry):
    cfg = _cfg(kinematics="none", start=(0.0, 0.0, 0.0, 5.0))
    w = WindowConfig(origin=(0, 0, 0), direction=(1, 1, 0), h_min=0.0, h_max=0.0, e_min=0.5, e_max=30)
    d = _driver(registry, cfg, window=w)
    m = d.measure(_req(0, 0.0, 8.0))  # Q = 0 is fine without a spectrometer
    assert m.angles is None and m.counts > 0
    with pytest.raises(RequestRefused, match="window"):
        d.measure(_req(1, 0.0, 31.0))
    with pytest.raises(RequestRefused, match="count_time"):
        d.measure(_req(2, 0.0, 8.0, t=0.01))


def test_monitor_requests_and_errors(registry):
    d = _driver(registry, _cfg(options={"monitor_rate": 100.0}))
    r = MeasurementRequest(id="m", seq=0, run_id="run", h=1.0, k=1.0, l=0.0, E=5.0, monitor=3000.0,
                           provenance=Provenance(phase="grid", policy="test"))
    m = d.measure(r)
    assert m.count_time == pytest.approx(30.0) and m.monitor == 3000.0
    with pytest.raises(ConfigError, match="instrument.truth"):
        _driver(registry, InstrumentConfig())
    with pytest.raises(ConfigError, match="truth.params"):
        _driver(registry, _cfg(truth=TruthConfig(backend="testflat", model="flat", params={"E1": 1.0})))
    with pytest.raises(ConfigError, match="instrument.options"):
        _driver(registry, _cfg(options={"sed": 1}))


def test_gaussian_noise_driver(registry):
    from tasai.config import NoiseConfig
    d = _driver(registry, _cfg(noise=NoiseConfig(kind="gaussian", gaussian_sigma=0.2)), seed=4)
    m = d.measure(_req(0, 1.0, 20.0))
    assert m.sigma == pytest.approx(0.2)
    assert abs(m.intensity - 0.5) < 1.0  # far from the mode: background + noise
