"""How much of a scan's ICP error against its prior map is the voxel grids', and what knowing it
is worth to the filter; docs/science.md's "The voxel grids' share of the error" comes from it.

    .venv/bin/python scripts/voxel_grids.py --data-root DATA [--profile demo] [-s 00 ...]
        [--stride 2] [--shifts 8] [--filter-sequence 00 ...] [--out FILE]

1. For every ``stride``-th frame of the named sequences (default: the profile's training
   sequences; test sequences are refused): ICP from the true pose on the standard grids (Open3D's
   anchors) and on ``shifts`` shifted grid phases of the same map (neucov.generation.regrid),
   against the filter's prior map (draw 0) and against a map built at the true mapping poses.
   Error energies E|u|^2 (cm^2) and E|omega|^2 of one grid and of the mean over 2, 4, ... grids.
2. The Gaussian negative log-likelihood per scan of the standard grid's error under: the fixed
   covariance (the training split's mean Y), the honest oracle (Y of the other map draws) and
   the regrid covariance (d d^T + S / n) + a * fixed for several a, each with the filter's
   floor; the a of the lowest NLL is the ``kalman.regrid_residual`` to use.
3. The Kalman filter (the pipeline's own evaluation, with that a) on ``--filter-sequence``
   (default: the training and validation sequences): ADE and NEES of fixed, regrid_icp,
   hessian_icp and the two oracles, and regrid_icp - fixed per sequence.

Writes a JSON (config hash, commit, date, machine) and prints Markdown tables.
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import time

import numpy as np

from neucov.evaluation import evaluate, load_table_covariances, make_localizer
from neucov.evaluation.report_header import result_header, write_result
from neucov.flows.catalog import Catalog
from neucov.generation import ProblemBuilder, regrid_covariance, regrid_offsets
from neucov.icp.factory import engine_name, make_engine
from neucov.lie import se3_exp, se3_log

RESIDUALS = (0.25, 0.5, 0.75, 1.0)
STRATEGIES = ["fixed", "regrid_icp", "hessian_icp", "oracle_other_draws", "oracle_own_map"]


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data-root", required=True, help="data root the profile's tables are under")
    p.add_argument("--profile", default="demo")
    p.add_argument("-s", "--sequence", action="append", help="step 1-2 sequence (repeatable)")
    p.add_argument("--stride", type=int, default=2, help="steps 1-2 on every n-th frame")
    p.add_argument("--shifts", type=int, default=8, help="grid phases per frame")
    p.add_argument("--filter-sequence", action="append", help="step 3 sequence (repeatable)")
    p.add_argument("--out", help="JSON file (default docs/results/voxel_grids_<date>.json)")
    return p.parse_args(argv)


def _energies(xi: np.ndarray) -> list[float]:
    """[E|u|^2 cm^2, E|omega|^2 mrad^2] of (..., 6) twists, averaged over all leading axes."""
    return [
        float(1e4 * np.mean(np.sum(xi[..., :3] ** 2, -1))),
        float(1e6 * np.mean(np.sum(xi[..., 3:] ** 2, -1))),
    ]


def grid_errors(builder: ProblemBuilder, engine, frame: int, shifts: int, seed: int):
    """From the truth: (6,) the standard grids' error, (shifts, 6) the shifted grids' errors and
    the (6, 6) regrid covariance at the standard grids' result (what the filter would get)."""
    T_std = engine.register(builder.build(frame).problem, np.eye(4)[None]).T_map_scan[0]
    offsets = regrid_offsets(builder, frame, T_std, engine, shifts, seed)
    errors = np.array([se3_log(T_std @ se3_exp(d)) for d in offsets])
    return se3_log(T_std), errors, regrid_covariance(offsets)


def _nll(C: np.ndarray, e: np.ndarray) -> float:
    out = [
        0.5 * (x @ np.linalg.solve(c, x) + np.linalg.slogdet(c)[1])
        for c, x in zip(C, e, strict=True)
    ]
    return float(np.mean(out))


def measure_grids(catalog, cfg, sequences, stride, shifts):
    lm, store = cfg.local_map, catalog.store()
    h, engine_id = cfg.result_hash(), engine_name(cfg.icp)
    engine = make_engine(cfg.icp, 1)
    floor = np.diag(cfg.kalman.floor_variances())
    e_std, e_grid, t_std, t_grid, honest, regrid, fixed = [], [], [], [], [], [], None
    for s in sequences:
        reader = catalog.open_sequence("sim", s)
        noisy = ProblemBuilder(reader, lm, cfg.seed)
        exact = lm.model_copy(update={"pose_noise_m": 0.0, "pose_noise_deg": 0.0})
        true = ProblemBuilder(reader, exact, cfg.seed)
        table = load_table_covariances(store, s, h, engine_id, lm.map_draws)
        fixed = table.train_mean
        index = {int(f): i for i, f in enumerate(table.frames)}
        for frame in [int(f) for f in table.frames][::stride]:
            a, b, C = grid_errors(noisy, engine, frame, shifts, cfg.seed)
            e_std.append(a)
            e_grid.append(b)
            regrid.append(C)
            a, b, _ = grid_errors(true, engine, frame, shifts, cfg.seed)
            t_std.append(a)
            t_grid.append(b)
            honest.append(table.cov_other_draws[index[frame]])
        print(f"{s}: {len(e_std)} frames so far", flush=True)
    e_std, e_grid, t_std, t_grid = map(np.array, (e_std, e_grid, t_std, t_grid))
    counts = [m for m in (1, 2, 4, 8, 16) if m <= shifts]

    def energies(std, grid):
        return {
            "standard grids": _energies(std),
            "one shifted grid": _energies(grid),
            **{f"mean of {m} shifted grids": _energies(grid[:, :m].mean(1)) for m in counts[1:]},
            "spread over the grids": [
                float(1e4 * np.mean(np.sum(grid[..., :3].var(1), -1))),
                float(1e6 * np.mean(np.sum(grid[..., 3:].var(1), -1))),
            ],
        }

    n = len(e_std)
    d = e_std - e_grid.mean(1)  # where the measurement sits from the grids' mean
    dd = np.array(regrid)
    nll = {
        "fixed (training mean)": _nll(np.broadcast_to(fixed + floor, (n, 6, 6)), e_std),
        "honest oracle (other map draws)": _nll(np.array(honest) + floor, e_std),
        **{f"regrid, a = {a:g}": _nll(dd + a * fixed + floor, e_std) for a in RESIDUALS},
    }
    best = min(RESIDUALS, key=lambda a: nll[f"regrid, a = {a:g}"])
    corr = [float(np.corrcoef(e_std[:, i], -d[:, i])[0, 1]) for i in range(6)]
    return {
        "frames": n,
        "filter_map": energies(e_std, e_grid),
        "true_mapping_poses": energies(t_std, t_grid),
        "corr_error_vs_minus_offset": corr,
        "nll_per_scan": nll,
        "best_regrid_residual": best,
    }


def filter_runs(catalog, cfg, sequences, residual, shifts):
    h = cfg.result_hash()  # the rows' (the grid shifts change no covariance of theirs)
    settings = cfg.kalman.model_copy(update={"regrid_residual": residual})
    lm = cfg.local_map.model_copy(update={"grid_shifts": shifts})
    cfg = cfg.model_copy(update={"kalman": settings, "local_map": lm})
    out = {}
    for s in sequences:
        reader = catalog.open_sequence("sim", s)
        ev = evaluate(
            reader, make_localizer(reader, cfg), settings, strategies=STRATEGIES,
            store=catalog.store(), config_hash=h, engine_name=engine_name(cfg.icp),
            seed=cfg.seed, regime=cfg.perturbation.regime, map_draws=cfg.local_map.map_draws,
        )  # fmt: skip
        out[s] = {
            r.strategy: {
                "ade_cm": 100 * r.ade_m,
                "mean_nees": None if r.nees is None else r.nees.mean_nees,
                "nees_bounds": None if r.nees is None else [r.nees.lower, r.nees.upper],
                "skipped": r.skipped,
            }
            for r in ev.results
        }
        print(f"{s}: " + ", ".join(f"{k} {v['ade_cm']:.3f}" for k, v in out[s].items()), flush=True)
    return out


def _interval(x: np.ndarray) -> list[float]:
    from scipy import stats

    half = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else 0
    return [float(x.mean() - half), float(x.mean() + half)]


def markdown(grids: dict, runs: dict) -> str:
    lines = ["| error energy | filter's map: u (cm^2) | omega (mrad^2) | true mapping poses: u "
             "(cm^2) | omega (mrad^2) |", "|---|---|---|---|---|"]  # fmt: skip
    for name, (u, w) in grids["filter_map"].items():
        tu, tw = grids["true_mapping_poses"][name]
        lines.append(f"| {name} | {u:.2f} | {w:.3f} | {tu:.2f} | {tw:.3f} |")
    lines += ["", "| covariance | NLL per scan |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in grids["nll_per_scan"].items()]
    names = STRATEGIES
    lines += ["", "| sequence | ICP only | " + " | ".join(names) + " | regrid - fixed |",
              "|---|" + "---|" * (len(names) + 2)]  # fmt: skip
    diffs = []
    for s, r in runs.items():
        cells = [f"{r[n]['ade_cm']:.3f}" if r[n]["skipped"] is None else "-" for n in names]
        diffs.append(r["regrid_icp"]["ade_cm"] - r["fixed"]["ade_cm"])
        lines.append(f"| {s} | {r['icp_only']['ade_cm']:.3f} | " + " | ".join(cells)
                     + f" | {diffs[-1]:+.3f} |")  # fmt: skip
    lo, hi = _interval(np.array(diffs))
    lines.append(f"\nregrid_icp - fixed, mean over sequences: {np.mean(diffs):+.3f} cm, 95% "
                 f"interval [{lo:+.3f}, {hi:+.3f}]")  # fmt: skip
    return "\n".join(lines)


def main(argv=None) -> int:
    args = _parse(argv)
    catalog = Catalog.load(data_root=args.data_root)
    cfg = catalog.config(args.profile)
    split = cfg.split
    training = [s for s in cfg.sim.sequences
                if s not in split.test_sequences and s not in split.val_sequences]  # fmt: skip
    sequences = args.sequence or training
    filtered = args.filter_sequence or [*training, *split.val_sequences]
    held_out = sorted(set([*sequences, *filtered]) & set(split.test_sequences))
    if held_out:
        print(f"error: {held_out} are test sequences of profile {args.profile}", file=sys.stderr)
        return 2
    header = result_header(
        "scripts/voxel_grids.py",
        f"the voxel grids' share of ICP's error, profile {args.profile}: grids on {sequences} "
        f"(every {args.stride}th frame, {args.shifts} phases), the filter on {filtered}",
        cfg.result_hash(),
    )
    t0 = time.perf_counter()
    grids = measure_grids(catalog, cfg, sequences, args.stride, args.shifts)
    runs = filter_runs(catalog, cfg, filtered, grids["best_regrid_residual"], args.shifts)
    text = markdown(grids, runs)
    print(text)
    write_result(
        args.out or f"docs/results/voxel_grids_{dt.date.today().isoformat()}.json",
        header,
        time.perf_counter() - t0,
        grids=grids,
        filter=runs,
        markdown=text,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
