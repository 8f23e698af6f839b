"""Simulate sensor sessions (wire-level, as `companion record` writes them) or a whole data set.

companion simulate --scenario s1 --depth 0.3 --duration 180 --seed 1 --out DIR
    writes one session (plus truth.csv, usbl_pings.csv, sim.json); --plot adds
    DIR/trajectory.png.
companion simulate --preset paper|paper-outages --out DIR [--small]
    writes the paper's data set and DIR/dataset.json (--small: a seconds-long variant;
    paper-outages: the same sessions with long DVL outages, the report's outage study).
--set KEY=VALUE changes any model parameter (dotted names of companion.sim.simulator.SimConfig,
values in JSON), e.g. --set dvl.noise_rel=0.01 --set usbl.outlier_prob=0.1.
See docs/simulator.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from companion.sim.catalog import SCENARIOS
from drivers.errors import ConfigError

_SINGLE_DEFAULTS = {"scenario": "s1", "depth": 0.3, "duration": 180.0, "seed": 0, "speed": 1.0}


def add_simulate(sub: Any) -> None:
    """The ``companion simulate`` subcommand and its options."""
    parser = sub.add_parser(
        "simulate",
        help="simulate wire-level sensor sessions, or a whole data set (--preset paper)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--scenario", choices=SCENARIOS, default=None, help="track (default s1)")
    parser.add_argument(
        "--depth", type=float, default=None, metavar="M", help="immersion depth in m (default 0.3)"
    )
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="seconds (default 180)"
    )
    parser.add_argument(
        "--seed", type=int, default=None, metavar="N", help="random seed (default 0)"
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=None,
        metavar="MPS",
        help="nominal speed through the water, 0.3..2 m/s (default 1.0)",
    )
    parser.add_argument(
        "--out", required=True, metavar="DIR", help="new session (or data-set) directory"
    )
    parser.add_argument(
        "--preset",
        choices=("paper", "paper-outages"),
        default=None,
        help="write a whole data set instead of one session (paper-outages: the same "
        "sessions with 20-60 s DVL outages, about 20 an hour)",
    )
    parser.add_argument(
        "--small", action="store_true", help="with --preset: the seconds-long test variant"
    )
    parser.add_argument(
        "--plot",
        action="store_true",
        help="write a PNG of the track and its fixes beside the session(s)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="override a model parameter (repeatable)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="with --preset: parallel processes (default: CPU count, at most 4)",
    )
    parser.add_argument(
        "--no-reference",
        action="store_true",
        help="a session as a vehicle without RTK records it: no reference source and no "
        "ground-truth files (what companion train --labels smoother trains on)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    parser.set_defaults(func=run)


def _parse_overrides(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"simulate: --set wants KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(text)
        except json.JSONDecodeError:
            out[key.strip()] = text  # a bare string, e.g. --set usbl.sentence=psimssb
    return out


def run(args: argparse.Namespace) -> int:
    """Run ``companion simulate``; 0 on success (errors are CompanionError, exit 2 upstream)."""
    overrides = _parse_overrides(args.overrides)
    if args.preset is not None:
        given = [f"--{k}" for k in _SINGLE_DEFAULTS if getattr(args, k) is not None]
        if args.no_reference:
            given.append("--no-reference")
        if given:
            raise ConfigError(f"simulate: {', '.join(given)} cannot be combined with --preset")
        return _run_preset(args, overrides)
    if args.small:
        raise ConfigError("simulate: --small needs --preset")
    if args.no_reference and args.plot:
        raise ConfigError("simulate: --plot draws the true track, which --no-reference leaves out")
    return _run_single(args, overrides)


def _run_single(args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate, with_overrides

    def pick(name: str) -> Any:
        value = getattr(args, name)
        return _SINGLE_DEFAULTS[name] if value is None else value

    cfg = with_overrides(
        SimConfig(
            scenario=pick("scenario"),
            depth_m=float(pick("depth")),
            duration_s=float(pick("duration")),
            seed=int(pick("seed")),
            speed_mps=float(pick("speed")),
        ),
        overrides,
    )
    out = Path(args.out)
    if args.no_reference:
        import shutil
        import tempfile

        from companion.sim.strip import strip_reference

        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise ConfigError(f"simulate: --out {out} exists and is not empty")
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=".sim-", dir=out.parent) as tmp:
            full = write_session(simulate(cfg), Path(tmp) / "s")
            details = json.loads((full / "sim.json").read_text(encoding="utf-8"))
            if out.exists():
                shutil.rmtree(out)  # an empty folder the user made for it
            path = out
            strip_reference(full, path)
    else:
        path = write_session(simulate(cfg), out)
        details = json.loads((path / "sim.json").read_text(encoding="utf-8"))
    c = details["counts"]
    rtk = "no reference" if args.no_reference else f"rtk {c['rtk']['samples']}"
    print(
        f"simulated {cfg.scenario} at {cfg.depth_m} m for {cfg.duration_s:g} s (seed {cfg.seed}) "
        f"-> {path}: ins {c['ins']['samples']}, dvl {c['dvl']['samples']}, "
        f"usbl {c['usbl']['fixes_sent']}/{c['usbl']['pings']} fixes, "
        f"sonar {c['sonar']['pings']} pings, {rtk}"
    )
    if args.plot:
        from companion.sim.plot import plot_session

        print(f"plot: {plot_session(path)}")
    return 0


def _run_preset(args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    from companion.sim.dataset import PRESETS, build_dataset, load_dataset, paper_specs

    specs = paper_specs(small=args.small)
    overrides = {**PRESETS[args.preset], **overrides}
    bar: Any = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), unit="session", desc="simulate", file=sys.stderr)

    def done(name: str) -> None:
        if bar is not None:
            bar.set_postfix_str(name)
            bar.update(1)

    try:
        manifest = build_dataset(
            args.out,
            specs,
            preset=args.preset,
            small=args.small,
            overrides=overrides,
            workers=args.workers,
            on_done=done,
        )
    finally:
        if bar is not None:
            bar.close()
    data = load_dataset(manifest)
    rows = data["rows_20hz_by_depth"]
    parts = [f"{d} m: {r['train']} train + {r['test']} test rows" for d, r in sorted(rows.items())]
    print(f"data set -> {manifest} ({len(data['trajectories'])} trajectories; {'; '.join(parts)})")
    if args.small and "dvl.outage_per_h" in PRESETS[args.preset]:
        print(
            "note: the --small sessions last seconds, shorter than the preset's 20-60 s DVL "
            "outages: they hold none (the outage study needs the full preset, or --set "
            "dvl.outage_mean_s=... shorter than the sessions)"
        )
    if args.plot:
        from companion.sim.plot import plot_session

        seen: set[tuple[str, float]] = set()
        for t in data["trajectories"]:
            key = (t["scenario"], t["depth_m"])
            if key not in seen:
                seen.add(key)
                print(f"plot: {plot_session(Path(args.out) / t['session'])}")
    return 0
