"""What a calibration study says (``instar-dask inspect STUDY``, its report): per policy and
condition, over the flights, each quantity's coverage of the 50 / 68 / 95 % intervals with its
binomial band, mean z² with its band, and the rank histogram's χ² test (Holm-corrected over the
quantities of that policy and condition)."""

from __future__ import annotations

import numpy as np

from instar_dask.stats.calibration import LEVELS, over_flights
from instar_dask.store.study import STATUS_OK, STATUS_STOPPED, open_study

#: Quantity groups the summary reports one by one (the parameters are summarised as a group).
KEY_GROUPS = ("lsd_", "_pd")
#: The quantities read one by one (tables, report figures): the landing-sensitive directions and
#: the state at parachute deployment.
LSD = ("lsd_1", "lsd_2", "lsd_3")
DEPLOY = ("r_x_pd", "r_y_pd", "r_z_pd", "v_x_pd", "v_y_pd", "v_z_pd")


def study_summary(path) -> dict:
    """{"flights", "units_done", "policies": {policy: {condition: {...}}}} (JSON-ready)."""
    ds = open_study(path).load()
    names = [str(q) for q in ds["quantity"].values]
    out = {"flights": int(ds.sizes["flight"]), "quantities": names, "levels": list(LEVELS), "policies": {},
           "landing_noise": _landing_noise(ds.attrs.get("config_toml", "")),
           "noise_state": _setting(ds.attrs.get("config_toml", ""), "calibration", "noise_state")}
    status = ds["status"].values  # (flight, condition, policy)
    out["units_done"] = int((status >= 0).all(axis=(1, 2)).sum())  # flights recorded under every condition
    for p, policy in enumerate(ds["policy"].values):
        per = {}
        for c, cond in enumerate(ds["condition"].values):
            st = status[:, c, p]
            ok = st == STATUS_OK
            res = over_flights(ds["rank"].values[ok, c, p], ds["z"].values[ok, c, p], ds["inside"].values[ok, c, p])
            cases = ds["cases"].values[st >= 0, c, p]
            per[str(cond)] = {
                "flights_recorded": int((st >= 0).sum()), "flights_ok": int(ok.sum()),
                "flights_stopped": int((st == STATUS_STOPPED).sum()),
                "mean_cases": float(cases.mean()) if cases.size else float("nan"),
                "per_quantity": {q: {"coverage": {f"{lv:.2f}": float(res["coverage"][i, j]) for i, lv in enumerate(LEVELS)},
                                     "band": {f"{lv:.2f}": [float(res["coverage_lo"][i, j]), float(res["coverage_hi"][i, j])]
                                              for i, lv in enumerate(LEVELS)},
                                     "mean_z2": float(res["mean_z2"][j]),
                                     "z2_band": [float(res["z2_lo"][j]), float(res["z2_hi"][j])],
                                     "rank_p": float(res["rank_p"][j]), "rank_p_holm": float(res["rank_p_holm"][j]),
                                     "rank_counts": res["rank_counts"][:, j].tolist()}
                                 for j, q in enumerate(names)},
            }
        out["policies"][str(policy)] = per
    return out


def _landing_noise(config_toml: str) -> str:
    """The study's [downselect] landing_noise ("none" when its config does not set it)."""
    return _setting(config_toml, "downselect", "landing_noise")


def _setting(config_toml: str, section: str, key: str) -> str:
    """A study's setting of [section] key ("none" when its config does not set it)."""
    import tomllib

    try:
        return str(tomllib.loads(config_toml).get(section, {}).get(key, "none"))
    except tomllib.TOMLDecodeError:
        return "unknown"


def _flag(v, band) -> str:
    return "" if not np.isfinite(v) or band[0] <= v <= band[1] else " *"


def summary_text(s: dict) -> str:
    """The study summary as plain-text tables (``*``: outside its 95 % band or rejected at 1 %)."""
    lines = [f"Calibration study: {s['units_done']} of {s['flights']} flights recorded under every condition "
             "(* = outside the 95 % band under calibration, or rank histogram rejected at 1 % after Holm)"]
    if s.get("landing_noise", "none") != "none":
        lines.append(f"reconstructed with the landing point's IMU-noise term ([downselect] landing_noise = "
                     f"\"{s['landing_noise']}\")")
    if s.get("noise_state", "none") != "none":
        lines.append("the state at parachute deployment conditioned on each case's noise draw ([calibration] "
                     f"noise_state = \"{s['noise_state']}\")")
    for policy, per in s["policies"].items():
        for cond, r in per.items():
            n = r["flights_ok"]
            lines += ["", f"{policy}, {cond}: {n} flight{'s' if n != 1 else ''} ({r['flights_stopped']} stopped, too "
                      f"few valid cases or budget), {r['mean_cases']:,.0f} cases per flight on average",
                      f"{'quantity':>12} {'cov 50 %':>10} {'cov 68 %':>10} {'cov 95 %':>10} {'mean z2':>9} {'rank p':>8}"]
            pq = r["per_quantity"]
            key = [q for q in pq if any(g in q for g in KEY_GROUPS)]
            params = [q for q in pq if q not in key]
            for q in key:
                lines.append(_row(q, pq[q]))
            if params:
                cov = {lv: [pq[q]["coverage"][lv] for q in params] for lv in ("0.50", "0.68", "0.95")}
                z2 = [pq[q]["mean_z2"] for q in params]
                rej = sum(1 for q in params if pq[q]["rank_p_holm"] < 0.01)
                lines.append(f"{'parameters':>12} " + " ".join(f"{np.nanmin(cov[lv]):>4.2f}-{np.nanmax(cov[lv]):<4.2f}"
                                                           for lv in cov)
                             + f" {np.nanmin(z2):>4.2f}-{np.nanmax(z2):<4.2f} {rej:>3d} rej. ({len(params)} parameters)")
    return "\n".join(lines)


def _row(q: str, r: dict) -> str:
    cells = [f"{r['coverage'][lv]:>8.3f}{_flag(r['coverage'][lv], r['band'][lv]):2}" for lv in ("0.50", "0.68", "0.95")]
    p = r["rank_p_holm"]
    return (f"{q:>12} " + " ".join(cells) + f" {r['mean_z2']:>7.2f}{_flag(r['mean_z2'], r['z2_band']):2}"
            f" {r['rank_p']:>8.3g}{' *' if np.isfinite(p) and p < 0.01 else ''}")


#: The README's table of the published studies: (row label, study under data/calibration, policy, condition).
README_ROWS = (
    ("smc, noise-free", "msl_calibration", "smc", "noise_free"),
    ("smc, noisy", "msl_calibration", "smc", "noisy"),
    ("smc + IMU-noise term, noisy", "msl_calibration_noise", "smc", "noisy"),
    ("smc + IMU-noise term, conditioned state, noisy", "msl_calibration_noise_state", "smc", "noisy"),
    ("instar, noise-free", "msl_calibration", "instar", "noise_free"),
    ("instar, noisy", "msl_calibration", "instar", "noisy"),
)


def markdown_table(root, rows=README_ROWS) -> str:
    """The README's calibration table from the studies under ``root`` (``*``: outside the band
    under calibration; the bands given are lsd_1's, i.e. of the flights that finished)."""
    from pathlib import Path

    summaries = {name: study_summary(Path(root) / name) for name in {r[1] for r in rows}}
    lines = ["| policy, flights | flights (stopped) | 68 % coverage, lsd_1 / 2 / 3 | 95 % coverage, lsd_1 / 2 / 3 "
             "| mean z², lsd_1 / 2 / 3 | state at parachute deploy (6): 68 % / 95 % / mean z² | rank tests "
             "rejected (1 %, Holm; of 9) | cases per flight | 95 % bands under calibration (68 % / 95 % / z²) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for label, name, policy, cond in rows:
        r = summaries[name]["policies"][policy][cond]
        pq = r["per_quantity"]
        lsd = [" / ".join(_cell(pq[q], lv) for q in LSD) for lv in ("0.68", "0.95", "z2")]
        outside = sum(bool(_cell(pq[q], lv).endswith("*")) for q in DEPLOY for lv in ("0.68", "0.95", "z2"))
        deploy = " / ".join(_span([_value(pq[q], lv) for q in DEPLOY]) for lv in ("0.68", "0.95", "z2"))
        rejected = sum(pq[q]["rank_p_holm"] < 0.01 for q in LSD + DEPLOY)
        b = pq["lsd_1"]
        bands = " / ".join(f"[{lo:.2f}, {hi:.2f}]" for lo, hi in (b["band"]["0.68"], b["band"]["0.95"], b["z2_band"]))
        lines.append(f"| {label} | {r['flights_recorded']} ({r['flights_stopped']} stopped) | {' | '.join(lsd)} | "
                     f"{deploy} ({outside} outside) | {rejected} | {r['mean_cases']:,.0f} | {bands} |")
    return "\n".join(lines)


def _value(r: dict, lv: str) -> float:
    return r["mean_z2"] if lv == "z2" else r["coverage"][lv]


def _cell(r: dict, lv: str) -> str:
    band = r["z2_band"] if lv == "z2" else r["band"][lv]
    return f"{_value(r, lv):.2f}" + _flag(_value(r, lv), band).strip()


def _span(values) -> str:
    return f"{min(values):.2f}-{max(values):.2f}"
