"""``tasai preview [CONFIG] [--model NAME] [--resolution FORM] [--plot map.png] [--json FILE] [--set key=value]``.

The expected intensity map over the configured window (the ``[window]`` cut × energy grid, ``n_h × n_e``)
as the instrument would see it: the observation model convolved with the instrument's resolution (Cooper-Nathans or Popovici) and the
kinematic mask (unreachable points are NaN in the map, ``null`` in JSON).  No counting noise.  The
resolution form is the source's own (the truth: ``truth.resolution``, default ``sampled``, the full 4-D
convolution; a candidate: its ``observation.resolution``); ``--resolution projected|linearised|sampled|none``
overrides it, so one map can be drawn convolved either way.

The source is the hidden truth (default; it needs ``[truth]``) or a candidate ``[[models]]`` entry by name,
whose parameters take their ``value``, else ``prior_mean``, else the midpoint of their bounds (the output
states which).  The JSON holds ``H``, ``E``, the maps (indexed ``[i_H][i_E]``) and, per Q on the path,
``"modes": [{"q": [h, k, l], "energies": [...], "weights": [...]}]``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("preview", help="expected intensity map of the truth or a candidate model over the window")
    p.add_argument("config", nargs="?", help="experiment TOML (default: the built-in pilot)")
    p.add_argument("--model", help="a candidate [[models]] name (default: the truth)")
    p.add_argument("--resolution", choices=["projected", "linearised", "sampled", "none"],
                   help="the convolution (default: the truth's truth.resolution / the model's observation.resolution)")
    p.add_argument("--plot", metavar="PNG", help="write a colour map (needs matplotlib)")
    p.add_argument("--json", metavar="FILE", help="write the map and modes as JSON ('-' for stdout)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.set_defaults(func=run)


def build_map(cfg, model_name: str | None = None, registry=None, resolution: str | None = None) -> dict:
    """Compute the preview (plain Python containers plus numpy arrays under ``_arrays``)."""
    import numpy as np
    from tasai.errors import ConfigError
    from tasai.physics.observation import NUISANCE, ObservationModel, truth_observation_config
    from tasai.physics.tas import TASModel
    from tasai.data.domain import experiment_domain
    if registry is None:
        from tasai.plugins import default_registry
        registry = default_registry()
    if model_name is None:
        truth = cfg.instrument.truth
        if truth is None:
            raise ConfigError("truth", "no [truth] table to preview; add one or pick a candidate with --model NAME")
        fwd = registry.create("backend", truth.backend, truth.model, **truth.backend_options)
        obs_cfg = truth_observation_config(cfg.instrument, cfg.observation)
        params = {k: float(v) for k, v in truth.params.items()}
        sources = {k: "truth" for k in params}
        label = "truth"
    else:
        names = [m.name for m in cfg.models]
        if model_name not in names:
            raise ConfigError("--model", f"no candidate model named {model_name!r}; models are {names}")
        mc = cfg.models[names.index(model_name)]
        fwd = registry.create("backend", mc.backend, mc.model, **mc.backend_options)
        obs_cfg = cfg.observation_for(mc.observation)
        params, sources = mc.start_values()
        label = f"model {model_name}"
    fwd.check_params({k: v for k, v in params.items() if k not in NUISANCE},
                     where="truth.params" if model_name is None else f"models.{model_name}.params")
    if resolution is not None:
        obs_cfg = obs_cfg.model_copy(update={"resolution": resolution})
    w = cfg.window
    cut = experiment_domain(cfg)
    tas = TASModel(cfg.instrument, cut_direction=w.direction if w is not None else None)
    obs = ObservationModel(fwd, obs_cfg, instrument=tas)
    full = obs.full_params(params)
    for k in NUISANCE:
        sources.setdefault(k, "observation default")
    if w is not None:
        Hs = np.linspace(w.h_min, w.h_max, w.n_h) if w.n_h > 1 else np.array([w.h_min])
        Es = np.linspace(w.e_min, w.e_max, w.n_e) if w.n_e > 1 else np.array([w.e_min])
    else:                           # a domain: along its path coordinate (1/A), jumps between parts included
        Hs, Es = np.linspace(*cut.h_range, 121), np.linspace(*cut.e_range, 100)
    HH, EE = np.meshgrid(Hs, Es, indexing="ij")
    hkl = cut.hkl(HH.ravel())
    E = EE.ravel()
    ok = tas.reachable_mask(hkl, E)
    sig = np.full(len(E), np.nan)
    inten = np.full(len(E), np.nan)
    if ok.any():
        s = tas.sigma_e(hkl[ok], E[ok]) if obs_cfg.resolution != "none" else None
        inten[ok] = obs.intensity(full, hkl[ok], E[ok], sigma_e=s)
        sig[ok] = s if s is not None else 0.0     # the projected sigma_E, for reference in every form
    qpath = cut.hkl(Hs)
    modes = fwd.modes({k: full[k] for k in fwd.param_names}, qpath)
    shape = (len(Hs), len(Es))
    return {"source": label, "params": full, "param_sources": sources, "noise": "none (expected intensity)",
            "resolution": obs_cfg.resolution, "axes": ["H", "E"], "H": Hs.tolist(), "E": Es.tolist(),
            "window": ({"origin": list(w.origin), "direction": list(w.direction)} if w is not None
                       else {"domain": cut.describe(), "H": "path coordinate (1/A)"}),
            "n_reachable": int(ok.sum()), "n_points": int(len(E)),
            "_arrays": {"intensity": inten.reshape(shape), "reachable": ok.reshape(shape),
                        "sigma_e": sig.reshape(shape), "qpath": qpath, "mode_e": modes.energies,
                        "mode_w": modes.weights}}


def _clean(a):
    return [[(float(x) if math.isfinite(float(x)) else None) for x in row] for row in a]


def to_json(p: dict) -> dict:
    arr = p["_arrays"]
    out = {k: v for k, v in p.items() if k != "_arrays"}
    out["intensity"] = _clean(arr["intensity"])
    out["sigma_e"] = _clean(arr["sigma_e"])
    out["reachable"] = arr["reachable"].tolist()
    out["modes"] = [{"q": [float(x) for x in q], "energies": [float(e) for e in es], "weights": [float(x) for x in ws]}
                    for q, es, ws in zip(arr["qpath"], arr["mode_e"], arr["mode_w"])]
    return out


def plot(p: dict, path: str) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        from tasai.errors import MissingDependencyError
        raise MissingDependencyError("--plot needs matplotlib (pip install matplotlib)") from None
    import numpy as np
    arr = p["_arrays"]
    H, E = np.asarray(p["H"]), np.asarray(p["E"])
    fig, ax = plt.subplots(figsize=(7, 4.5))
    data = np.ma.masked_invalid(arr["intensity"].T)
    from matplotlib.colors import LogNorm
    pos = data.compressed()[data.compressed() > 0]
    norm = LogNorm(vmin=float(pos.min()), vmax=float(pos.max())) if pos.size and pos.max() > pos.min() else None
    mesh = ax.pcolormesh(H, E, data, shading="nearest", cmap="viridis", norm=norm)
    fig.colorbar(mesh, ax=ax, label="expected intensity (counts/s, log scale)" if norm else "expected intensity")
    for j in range(arr["mode_e"].shape[1]):
        wj = arr["mode_w"][:, j]
        ej = np.where(wj > 0, arr["mode_e"][:, j], np.nan)
        ax.plot(H, ej, "w--", lw=0.8)
    ax.set_ylim(E.min(), E.max())
    if "direction" in p["window"]:
        d = p["window"]["direction"]
        ax.set_xlabel(f"H  (Q = origin + H*({d[0]:g}, {d[1]:g}, {d[2]:g}))")
    else:
        ax.set_xlabel("H: the domain's path coordinate (1/Å; jumps between its parts included)")
    ax.set_ylabel("E (meV)")
    ax.set_title(f"preview: {p['source']}, resolution {p['resolution']} (grey: unreachable)")
    ax.set_facecolor("0.85")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    import numpy as np
    from tasai.config import load_config
    from tasai.commands import check_output_path
    for key, path in (("--plot", args.plot), ("--json", args.json)):
        if path and path != "-":
            check_output_path(path, key)
    cfg, _ = load_config(args.config, list(args.set))
    p = build_map(cfg, args.model, resolution=args.resolution)
    inten = p["_arrays"]["intensity"]
    print(f"preview of the {p['source']} over H in [{p['H'][0]:g}, {p['H'][-1]:g}] x E in [{p['E'][0]:g}, "
          f"{p['E'][-1]:g}] meV ({len(p['H'])} x {len(p['E'])} grid), resolution: {p['resolution']}, no noise")
    print("parameters: " + ", ".join(f"{k}={v:.4g} ({p['param_sources'].get(k, '?')})" for k, v in p["params"].items()))
    print(f"reachable: {p['n_reachable']}/{p['n_points']} points (unreachable = NaN)")
    if p["n_reachable"]:
        i, j = np.unravel_index(np.nanargmax(inten), inten.shape)
        print(f"intensity: min {np.nanmin(inten):.4g}, max {np.nanmax(inten):.4g} at H={p['H'][i]:.4g}, "
              f"E={p['E'][j]:.4g} meV; sigma_E {np.nanmin(p['_arrays']['sigma_e']):.3g}-"
              f"{np.nanmax(p['_arrays']['sigma_e']):.3g} meV")
    if args.json:
        text = json.dumps(to_json(p))
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text)
            print(f"wrote {args.json}")
    if args.plot:
        plot(p, args.plot)
        print(f"wrote {args.plot}")
    return 0
