"""Targets against the number of map draws: the noise of Y and the honest oracle's ADE.

    .venv/bin/python scripts/map_draws_noise.py OUT_JSON [--sequences 00 01] [--n-scans 30]
        [--draws 5 10 20 40] [--trials-per-draw 2] [--work DIR]

Simulated drives with the demo profile's settings (sensor, local map, regime, engine, filter),
except the drive length and the trials: every scan gets max(draws) map draws with
``trials-per-draw`` trials each (trial i against draw i mod max(draws)). Draws are seeded by
their index alone, so the trials of draws 0..D-1 are exactly the trials a run with
``map_draws = D`` would spread over its D maps; one generation gives every D of the list. For each
D, per scan: Y_D from those trials (the paper's uncentred 1/(n-1) sum xi xi^T), the noise
reference KL(Y even draws || Y odd draws) (neucov.learning.table2's half_covariances and
kl_per_scan, floored and bare), and the honest oracle Y from draws 1..D-1 (draw 0 is the
filter's map). The filter (the demo's Kalman settings, the drive's own IMU, measurements against
draw 0) then runs with ICP only, fixed (the drive's mean Y over all draws), the oracle over all D
draws and the honest oracle, and reports ADE per strategy and D. It also reports how much trials
within one draw differ, against the spread between draws.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import sys
from pathlib import Path

import numpy as np

from neucov.evaluation.report_header import commit_label

REPO = Path(__file__).resolve().parents[1]


def demo_config(n_draws: int, trials_per_draw: int, n_scans: int, rerender_noise: bool = False):
    import yaml

    from neucov.config import build_config, deep_update

    profiles = yaml.safe_load((REPO / "data_catalog.yaml").read_text())["profiles"]
    values = deep_update(
        dict(profiles["demo"]),
        {
            "sim": {"n_scans": n_scans},
            "local_map": {"map_draws": n_draws, "rerender_noise": rerender_noise},
            "perturbation": {"n_trials": n_draws * trials_per_draw},
            "generation": {"store_trials": True, "shard_size": 1000, "icp_threads": 1},
        },
    )
    values["profile"] = "demo"
    return build_config(values)


def trials_of(trials_root: Path, sequence: str, cfg_hash: str) -> dict[int, np.ndarray]:
    """frame -> (n, 6) xi_err in trial order."""
    from neucov.sql import connect

    con = connect({"trials": trials_root})
    rows = con.execute(
        "SELECT frame, trial, xi_err FROM trials WHERE sequence = ? AND config_hash = ? "
        "ORDER BY frame, trial",
        [sequence, cfg_hash],
    ).fetchall()
    con.close()
    out: dict[int, list] = {}
    for frame, _, xi in rows:
        out.setdefault(int(frame), []).append(xi)
    return {f: np.asarray(x, dtype=np.float64) for f, x in out.items()}


def uncentred(xi: np.ndarray) -> np.ndarray:
    return xi.T @ xi / (len(xi) - 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--sequences", nargs="+", default=["00", "01"])
    ap.add_argument("--n-scans", type=int, default=30)
    ap.add_argument("--draws", type=int, nargs="+", default=[5, 10, 20, 40])
    ap.add_argument("--trials-per-draw", type=int, default=2)
    ap.add_argument("--frames", type=int, nargs=2, default=None, metavar=("FIRST", "LAST"))
    ap.add_argument("--cell-m", type=float, default=None, help="the fast engine's grid cell")
    ap.add_argument(
        "--rerender-noise", action="store_true", help="local_map.rerender_noise for draws 1.."
    )
    ap.add_argument("--work", type=Path, default=Path("/tmp/neucov_map_draws"))
    args = ap.parse_args()

    from neucov.datasets import KittiOdometryReader
    from neucov.evaluation import make_localizer, motion_input
    from neucov.evaluation.sequence import evaluate_sequence
    from neucov.evaluation.stage import evaluation_frames
    from neucov.evaluation.strategies import StrategyCovariances, check_positive_definite
    from neucov.generation import job as generate
    from neucov.icp.fast_engine import FastEngine
    from neucov.learning.table2 import half_covariances, kl_per_scan
    from neucov.sim import simulate_sequence

    d_max, t = max(args.draws), args.trials_per_draw
    cfg = demo_config(d_max, t, args.n_scans, args.rerender_noise)
    cfg_hash = cfg.result_hash()
    data = args.work / "sim"
    floor = cfg.kalman.floor_variances()
    # The grid's cell only trades its build time against query time: the neighbours, and so the
    # trials, are the same (ties aside); a coarser cell suits a map that gets few trials.
    grid = {} if args.cell_m is None else {"cell_m": args.cell_m}
    engine = FastEngine(cfg.icp, n_threads=cfg.generation.icp_threads, **grid)
    per_sequence, kl_rows, within = {}, {D: [] for D in args.draws}, []
    gen_seconds, n_scans_done = 0.0, 0
    for seq in args.sequences:
        if not (data / "sequences" / seq / "sim_info.json").is_file():
            simulate_sequence(data, seq, cfg.sim)
        reader = KittiOdometryReader(data, seq)
        frames = [f for f in reader.frames if reader.has_scan(f)]
        if args.frames:
            frames = [f for f in frames if args.frames[0] <= f <= args.frames[1]]
        # One table folder per drive, so drives can be generated by separate processes first.
        roots = {name: args.work / "tables" / seq / name for name in generate.TABLES}
        timing = args.work / "tables" / seq / f"generation_{cfg_hash}.json"
        spent = json.loads(timing.read_text()) if timing.is_file() else {"scans": 0, "seconds": 0}
        for i in range(0, len(frames), 5):  # written every five frames
            chunk = tuple(frames[i : i + 5])
            shard = generate.Shard(seq, chunk, ("test",) * len(chunk))
            report = generate.process_shard(reader, shard, cfg, roots, engine=engine)
            spent["scans"] += report.done
            spent["seconds"] += report.seconds if report.done else 0.0
            timing.write_text(json.dumps(spent))
            print(seq, chunk[0], "generated", report.done, "failed", report.failed,
                  f"{report.seconds:.0f} s", flush=True)  # fmt: skip
        gen_seconds += spent["seconds"]
        n_scans_done += spent["scans"]
        xi = trials_of(roots["trials"], seq, cfg_hash)
        draw_of = np.arange(d_max * t) % d_max
        Y = {}  # (D, kind) -> frame -> (6, 6)
        for f, x in xi.items():
            # Trials within one draw against the spread between draws (trace ratio).
            if t >= 2:
                a, b = x[:d_max], x[d_max : 2 * d_max]
                w = np.sum((a - b) ** 2) / 2 / d_max
                within.append(w / np.trace(uncentred(x)))
            for D in args.draws:
                sub = x[draw_of < D]
                Y.setdefault((D, "all"), {})[f] = uncentred(sub)
                Y.setdefault((D, "other"), {})[f] = uncentred(x[(draw_of < D) & (draw_of > 0)])
                A, B = half_covariances(sub, D)
                kl_rows[D].append((A, B))
        localizer = make_localizer(reader, cfg)
        eval_frames = evaluation_frames(reader, tuple(args.frames) if args.frames else None)
        motion = motion_input(reader, eval_frames, cfg.kalman, seed=0)
        measured = localizer.frames_with_map(eval_frames)

        def strategy(name, covs, measured=measured, seq=seq):
            C = np.stack([covs[int(f)] for f in measured]) + np.diag(floor)
            return StrategyCovariances(name, check_positive_definite(name, seq, measured, C))

        all_max = Y[(d_max, "all")]
        mean = np.mean([all_max[int(f)] for f in measured], axis=0)
        strategies = [strategy("fixed", {int(f): mean for f in measured})]
        for D in args.draws:
            strategies.append(strategy(f"oracle_all_D{D}", Y[(D, "all")]))
            strategies.append(strategy(f"oracle_other_D{D}", Y[(D, "other")]))
        ev = evaluate_sequence(reader, eval_frames, localizer, motion, strategies, cfg.kalman)
        per_sequence[seq] = {r.strategy: r.ade_m for r in ev.results if r.ade_m is not None}
        print(seq, {k: round(v * 100, 3) for k, v in per_sequence[seq].items()}, "cm")

    results = {}
    for D in args.draws:
        A = np.stack([a for a, _ in kl_rows[D]])
        B = np.stack([b for _, b in kl_rows[D]])
        kl, bare = kl_per_scan(A, B), kl_per_scan(A, B, floored=False)
        ade_other = [per_sequence[s][f"oracle_other_D{D}"] for s in args.sequences]
        ade_all = [per_sequence[s][f"oracle_all_D{D}"] for s in args.sequences]
        results[str(D)] = {
            "n_trials": D * t,
            "noise_kl_floored_median": float(np.nanmedian(kl)),
            "noise_kl_floored_mean": float(np.nanmean(kl)),
            "noise_kl_bare_median": float(np.nanmedian(bare)),
            "ade_oracle_other_cm": float(np.mean(ade_other) * 100),
            "ade_oracle_all_cm": float(np.mean(ade_all) * 100),
        }
        print(D, results[str(D)])
    for name in ("icp_only", "fixed"):
        print(name, np.mean([per_sequence[s][name] for s in args.sequences]) * 100, "cm")
    commit = commit_label()
    out = {
        "what": "noise reference KL and honest-oracle ADE against the number of map draws",
        "command": "python scripts/map_draws_noise.py " + " ".join(sys.argv[1:]),
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "commit": commit,
        "machine": f"{platform.machine()} {platform.processor() or ''} "
        f"{__import__('os').cpu_count()} CPUs".strip(),
        "config_hash": cfg_hash,
        "config": cfg.model_dump(mode="json"),
        "sequences": args.sequences,
        "n_scans_per_sequence": args.n_scans,
        "frames": args.frames,
        "engine_cell_m": args.cell_m,
        "n_scans_total": n_scans_done,
        "trials_per_draw": t,
        "generation_seconds_per_scan": gen_seconds / max(n_scans_done, 1),
        "generation_seconds_per_draw": gen_seconds / max(n_scans_done, 1) / d_max,
        "within_draw_share_median": float(np.median(within)) if within else None,
        "by_draws": results,
        "ade_cm_per_sequence": {
            s: {k: v * 100 for k, v in r.items()} for s, r in per_sequence.items()
        },
        "ade_icp_only_cm": float(np.mean([per_sequence[s]["icp_only"] for s in args.sequences]))
        * 100,
        "ade_fixed_cm": float(np.mean([per_sequence[s]["fixed"] for s in args.sequences])) * 100,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print("wrote", args.out)


if __name__ == "__main__":
    main()
