"""Where a scan's ICP error against its prior map comes from, measured on a generated dataset;
docs/science.md's "What the error is made of" comes from this script.

    .venv/bin/python scripts/error_sources.py --data-root DATA [--profile demo] [-s 00 ...]
        [--rerender-stride 2] [--out FILE]

For every frame of the named simulated sequences (default: the profile's training sequences;
its test sequences are refused, so nothing here is read off a held-out drive):

1. the trials table's errors, split by map draw (trial i on draw i mod map_draws, draw 0 the
   filter's map): the spread within one draw (the start's), the part common to the draws that
   are not the filter's (mean over draws, less its sampling variance: what the honest oracle
   knows of the scan) and the part that changes from draw to draw (the map's pose noise);
2. ICP from the true pose against the local map built at the TRUE mapping poses (no pose noise
   at all): the error that remains without map noise, and its correlation, per twist
   component, with the draws' mean error of step 1;
3. the same after drawing every scan's sensor noise again (the reference scan and every map
   scan, `neucov.sim.ScanRenderer`): what of that error is the scene's geometry and the voxel
   grids', not the sensor noise;
4. the lag-1 autocorrelation of step 2's error along the drive (consecutive frames share all but
   one scan of their local maps), what a filter that takes its measurement errors as
   independent from scan to scan does not model.

Energies are E|u|^2 (m^2, translation) and E|omega|^2 (rad^2) per frame, averaged over frames.
Writes a JSON (per sequence and pooled; the config hash, commit, date and machine) and prints a
Markdown table.
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import time

import numpy as np

from neucov.draws import FILTER_DRAW, load_trial_errors, map_draw
from neucov.evaluation.report_header import result_header, write_result
from neucov.flows.catalog import Catalog
from neucov.generation.localmap import ProblemBuilder, build_local_map, voxel_down_sample
from neucov.icp.engine import IcpProblem
from neucov.icp.factory import engine_name, make_engine
from neucov.lie import se3_log
from neucov.sim import ScanRenderer

TWIST = ("x", "y", "z", "roll", "pitch", "yaw")


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data-root", required=True, help="data root the profile's tables are under")
    p.add_argument("--profile", default="demo")
    p.add_argument("-s", "--sequence", action="append", help="sequence (repeatable)")
    p.add_argument("--rerender-stride", type=int, default=2, help="step 3 on every n-th frame")
    p.add_argument("--out", help="JSON file (default docs/results/error_sources_<date>.json)")
    return p.parse_args(argv)


def _energy(xi: np.ndarray) -> list[float]:
    """[E|u|^2, E|omega|^2] of (F, 6) twists."""
    return [float(np.mean(np.sum(xi[:, :3] ** 2, 1))), float(np.mean(np.sum(xi[:, 3:] ** 2, 1)))]


def _corr(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    return {n: float(np.corrcoef(a[:, i], b[:, i])[0, 1]) for i, n in enumerate(TWIST)}


def measure_sequence(catalog, cfg, sequence: str, rerender_stride: int) -> dict:
    lm = cfg.local_map
    errors = load_trial_errors(catalog.store(), cfg.result_hash(), engine_name(cfg.icp), [sequence])
    draws = map_draw(errors.trial, lm.map_draws)
    reader = catalog.open_sequence("sim", sequence)
    true_map = ProblemBuilder(
        reader, lm.model_copy(update={"pose_noise_m": 0.0, "pose_noise_deg": 0.0}), cfg.seed
    )
    renderer = ScanRenderer(reader.root, sequence)
    engine = make_engine(cfg.icp, 1)
    identity = np.eye(4)[None]
    within, common, changing, total, draw_mean, b_true = [], [], [], [], [], []
    rerendered, rerender_ref = [], []
    frames = sorted({int(f) for f in errors.frame})
    for k, frame in enumerate(frames):
        mine = errors.frame == frame
        xi, d = errors.xi_err[mine], draws[mine]
        others = [
            x for x in (xi[d == j] for j in range(lm.map_draws) if j != FILTER_DRAW) if len(x)
        ]
        means = np.array([x.mean(0) for x in others])
        mu = means.mean(0)
        var_between = means.var(0, ddof=1) if len(means) > 1 else np.zeros(6)
        within.append(np.mean([x.var(0) for x in others], 0))
        common.append(mu**2 - var_between / len(means))  # unbiased for (E mu)^2
        changing.append(var_between)
        total.append(np.mean(xi**2, 0))
        draw_mean.append(mu)
        problem = true_map.build(frame).problem
        b_true.append(se3_log(engine.register(problem, identity).T_map_scan[0]))
        if k % rerender_stride == 0:
            scan = renderer.render(frame, 1).points_velo.astype(np.float32).astype(np.float64)
            neighbours = true_map.neighbours(frame)
            scans = {
                j: renderer.render(j, 1).points_velo.astype(np.float32).astype(np.float64)
                for j in neighbours
            }
            poses = {j: reader.pose(j) for j in [*neighbours, frame]}
            lmap = build_local_map(frame, scans, poses, neighbours, lm)
            noisy = IcpProblem(voxel_down_sample(scan, lm.scan_voxel_m), lmap.points, lmap.normals)
            rerendered.append(se3_log(engine.register(noisy, identity).T_map_scan[0]))
            rerender_ref.append(b_true[-1])
    per_frame = dict(
        within=within, common=common, changing=changing, total=total, draw_mean=draw_mean,
        b_true=b_true, rerendered=rerendered, rerender_ref=rerender_ref,
    )  # fmt: skip
    out = summarise({n: np.array(v) for n, v in per_frame.items()}, len(frames))
    # Consecutive frames share all but one map scan: how alike their errors are along the drive.
    b = np.array(b_true)
    out["lag1_autocorr_true_mapping_poses"] = _corr(b[:-1], b[1:])
    return out


def summarise(a: dict[str, np.ndarray], n_frames: int) -> dict:
    def parts(v):  # per-frame component energies -> [translation m^2, rotation rad^2]
        return [float(np.mean(v[:, :3].sum(1))), float(np.mean(v[:, 3:].sum(1)))]

    return {
        "frames": n_frames,
        "trials_energy_total": parts(a["total"]),
        "within_one_draw": parts(a["within"]),
        "common_to_all_draws": parts(a["common"]),
        "changing_between_draws": parts(a["changing"]),
        "icp_error_true_mapping_poses": _energy(a["b_true"]),
        "corr_true_mapping_poses_vs_draw_mean": _corr(a["b_true"], a["draw_mean"]),
        "rerendered_frames": len(a["rerendered"]),
        "icp_error_rerendered_sensor_noise": _energy(a["rerendered"]),
        "corr_rerendered_vs_original_noise": _corr(a["rerendered"], a["rerender_ref"]),
        "_per_frame": a,
    }


def _pool(results: dict[str, dict]) -> dict:
    per_frame = [r["_per_frame"] for r in results.values()]
    arrays = {n: np.concatenate([a[n] for a in per_frame]) for n in per_frame[0]}
    out = summarise(arrays, sum(r["frames"] for r in results.values()))
    lag = [r["lag1_autocorr_true_mapping_poses"] for r in results.values()]
    out["lag1_autocorr_true_mapping_poses"] = {
        n: float(np.mean([v[n] for v in lag])) for n in TWIST
    }
    return out


def _row(name: str, r: dict) -> str:
    tot = r["trials_energy_total"][0]
    share = [r[k][0] / tot for k in ("within_one_draw", "common_to_all_draws")]
    share.append(r["changing_between_draws"][0] / tot)
    c1 = np.mean(list(r["corr_true_mapping_poses_vs_draw_mean"].values()))
    c2 = np.mean(list(r["corr_rerendered_vs_original_noise"].values()))
    lag = np.mean(list(r["lag1_autocorr_true_mapping_poses"].values()))
    return (
        f"| {name} | {r['frames']} | {1e4 * tot:.2f} | {share[0]:.1%} | {share[1]:.1%} | "
        f"{share[2]:.1%} | {1e4 * r['icp_error_true_mapping_poses'][0]:.2f} | {c1:.2f} | "
        f"{1e4 * r['icp_error_rerendered_sensor_noise'][0]:.2f} | {c2:.2f} | {lag:.2f} |"
    )


def main(argv=None) -> int:
    args = _parse(argv)
    catalog = Catalog.load(data_root=args.data_root)
    cfg = catalog.config(args.profile)
    sequences = args.sequence or [
        s
        for s in cfg.sim.sequences
        if s not in cfg.split.test_sequences and s not in cfg.split.val_sequences
    ]
    held_out = sorted(set(sequences) & set(cfg.split.test_sequences))
    if held_out:
        print(f"error: {held_out} are test sequences of profile {args.profile}", file=sys.stderr)
        return 2
    header = result_header(
        "scripts/error_sources.py",
        f"sources of ICP's error against the prior map, profile {args.profile}, sequences "
        f"{sequences}",
        cfg.result_hash(),
    )
    t0 = time.perf_counter()
    results = {s: measure_sequence(catalog, cfg, s, args.rerender_stride) for s in sequences}
    pooled = _pool(results)
    lines = [
        "| sequence | frames | E\\|b\\|^2 (cm^2) | within a draw | common to the draws | "
        "between draws | E\\|b\\|^2 true mapping poses (cm^2) | corr with the draws' mean | "
        "E\\|b\\|^2 sensor noise redrawn (cm^2) | corr with the original noise | "
        "lag-1 autocorrelation along the drive |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *[_row(s, r) for s, r in results.items()],
        _row("all", pooled),
    ]
    print("\n".join(lines))
    today = dt.date.today().isoformat()
    strip = lambda r: {k: v for k, v in r.items() if not k.startswith("_")}  # noqa: E731
    write_result(
        args.out or f"docs/results/error_sources_{today}.json",
        header,
        time.perf_counter() - t0,
        units="translation m^2, rotation rad^2 (per frame, averaged over frames)",
        per_sequence={s: strip(r) for s, r in results.items()},
        pooled=strip(pooled),
        markdown="\n".join(lines),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
