"""The benchmark suite runner: ``python -m bench [--quick] [--only NAME ...] [--out DIR] [--strict]``.

Convention for a benchmark module in ``bench/``: it exposes ``run(quick: bool = False) -> dict[str, float]``
(figure name -> value; the name carries the unit, e.g. ``coupled_step_median_us``) and optionally
``TARGETS: dict[str, tuple[str, float]]`` (figure -> ("<=" or ">=", bound)). After ``run`` it may also
leave ``SKIPPED: dict[str, str]`` (thing -> why it was not measured) and ``NOTES: list[str]``.

The runner imports each registered module (a missing module or one that raises is reported and
skipped, never faked), times it, prints a table with the targets and pass/miss, and writes
``results.json`` and ``BENCHMARKS.md`` with the machine, CPU model, load, Python and library versions,
date and git commit. Where they go: ``--out DIR`` if given; else a full run publishes them
(``bench/results.json`` and ``BENCHMARKS.md`` at the repository root, both checked in), while a
``--quick`` run, and a full run in which a bench errored (unless ``--force``), write them into the
git-ignored ``bench-local/`` and leave the published ones as they are.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import importlib
import json
import math
import os
import platform
import subprocess
import sys
import time
import traceback
from importlib import metadata
from pathlib import Path
from typing import Any

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent
#: where runs that are not published go (under ROOT, git-ignored): --quick, or a full run with errors
LOCAL_DIR_NAME = "bench-local"

#: suite name -> module (in the order they run)
REGISTRY: dict[str, str] = {
    "peers": "bench.peers",
    "core": "bench.bench_core",
    "ik": "bench.bench_ik",
    "loop": "bench.bench_loop",
    "training": "bench.bench_training",
    "service": "bench.bench_service",
    "scene": "bench.bench_scene",
}

VERSIONED = ("reactive-dmp", "numpy", "scipy", "torch", "pin", "scikit-learn", "fastapi",
             "movement-primitives", "pytransform3d", "pydmps")


# --- environment -------------------------------------------------------------------------------------------


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) / 2**20
    except (OSError, ValueError, IndexError):
        pass
    return None


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def busy_processes(limit: int = 5, min_cpu: float = 20.0) -> list[str]:
    """Other processes using >= ``min_cpu`` % CPU right now (``ps``), to record a shared machine."""
    try:
        out = subprocess.run(["ps", "-eo", "pid=,pcpu=,args=", "--sort=-pcpu"], capture_output=True, text=True,
                             timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    busy = []
    for line in out.splitlines():
        parts = line.split(None, 2)
        if len(parts) < 3 or int(parts[0]) == os.getpid():
            continue
        try:
            cpu = float(parts[1])
        except ValueError:
            continue
        if cpu >= min_cpu:
            busy.append(f"{parts[2][:80]} ({cpu:.0f} % CPU)")
        if len(busy) >= limit:
            break
    return busy


def _git(*args: str, strip: bool = True) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if strip else out.stdout


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in VERSIONED:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def environment() -> dict[str, Any]:
    dirty = _git("status", "--porcelain", "--untracked-files=no", strip=False)
    mem = memory_gib()
    return {
        "date_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "machine": platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "memory_gib": None if mem is None else round(mem, 1),
        "os": platform.platform(),
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty_files": [] if not dirty else [line[3:] for line in dirty.splitlines() if len(line) > 3],
        "versions": versions(),
        "blas_threads": 1,
    }


def machine_line(env: dict[str, Any]) -> str:
    mem = f", {env['memory_gib']} GiB" if env.get("memory_gib") else ""
    return f"{env['machine']}, {env['cpu_model']}, {env['cpu_count']} logical CPUs{mem}, {env['os']}"


# --- running -----------------------------------------------------------------------------------------------


def check_target(value: float, target: tuple[str, float]) -> bool:
    op, bound = target
    if op == "<=":
        return value <= bound
    if op == ">=":
        return value >= bound
    raise ValueError(f"target operator must be '<=' or '>=', got {op!r}")


def run_one(name: str, module_name: str, quick: bool) -> dict[str, Any]:
    """Import and run one benchmark module; never raises."""
    entry: dict[str, Any] = {"module": module_name, "status": "ok"}
    try:
        mod = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = module_name if exc.name == module_name else exc.name
        entry.update(status="missing" if exc.name == module_name else "error",
                     reason=f"module {missing} not found" if exc.name == module_name
                     else f"import failed: ModuleNotFoundError: {exc}")
        return entry
    except Exception as exc:  # noqa: BLE001 - report, never crash the suite
        entry.update(status="error", reason=f"import failed: {type(exc).__name__}: {exc}")
        return entry
    fn = getattr(mod, "run", None)
    if not callable(fn):
        entry.update(status="missing", reason=f"{module_name} has no run(quick) entry point yet")
        return entry
    t0 = time.perf_counter()
    try:
        raw = fn(quick=quick)
    except Exception as exc:  # noqa: BLE001
        entry.update(status="error", reason=f"run raised {type(exc).__name__}: {exc}",
                     traceback=traceback.format_exc(limit=8), seconds=time.perf_counter() - t0)
        return entry
    entry["seconds"] = time.perf_counter() - t0
    figures: dict[str, float] = {}
    for key, value in dict(raw).items():
        try:
            fv = float(value)
        except (TypeError, ValueError):
            continue
        figures[str(key)] = fv if math.isfinite(fv) else float("nan")
    targets = dict(getattr(mod, "TARGETS", {}) or {})
    entry["figures"] = figures
    entry["targets"] = {}
    for fig, (op, bound) in targets.items():
        value = figures.get(fig)
        passed = None if value is None or math.isnan(value) else check_target(value, (op, bound))
        entry["targets"][fig] = {"op": op, "bound": bound, "pass": passed}
    skipped = getattr(mod, "SKIPPED", None)
    if skipped:
        entry["skipped"] = {str(k): str(v) for k, v in dict(skipped).items()}
    notes = getattr(mod, "NOTES", None)
    if notes:
        entry["notes"] = [str(n) for n in notes]
    return entry


def _fmt(value: float) -> str:
    if math.isnan(value):
        return "nan"
    a = abs(value)
    if a != 0 and (a >= 1e5 or a < 1e-2):
        return f"{value:.4g}"
    return f"{value:.3f}" if a < 10 else f"{value:.1f}"


def table_rows(results: dict[str, Any]) -> list[tuple[str, str, str, str, str]]:
    rows = []
    for name, entry in results.items():
        if entry["status"] != "ok":
            rows.append((name, f"({entry['status']}: {entry.get('reason', '')})", "", "", ""))
            continue
        for fig, value in entry["figures"].items():
            t = entry["targets"].get(fig)
            target = f"{t['op']} {_fmt(t['bound'])}" if t else ""
            verdict = "" if not t else ("n/a" if t["pass"] is None else ("pass" if t["pass"] else "MISS"))
            rows.append((name, fig, _fmt(value), target, verdict))
        for fig, t in entry["targets"].items():
            if fig not in entry["figures"]:
                rows.append((name, fig, "not measured", f"{t['op']} {_fmt(t['bound'])}", "n/a"))
        for what, why in entry.get("skipped", {}).items():
            rows.append((name, f"SKIPPED {what}", why, "", ""))
    return rows


def print_table(results: dict[str, Any]) -> None:
    rows = [("bench", "figure", "value", "target", "")] + table_rows(results)
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    widths[1] = min(widths[1], 60)
    for i, r in enumerate(rows):
        print("  ".join(c.ljust(w) if j < 2 else c.rjust(w) for j, (c, w) in enumerate(zip(r, widths, strict=True))))
        if i == 0:
            print("  ".join("-" * w for w in widths))


def merge_results(json_path: Path, results: dict[str, Any]) -> dict[str, Any]:
    """The benches of an earlier ``results.json`` that this run did not repeat, then this run's, in
    registry order; each kept entry carries the ``run`` (commit, date, command) it came from."""
    if not json_path.exists():
        return results
    old = json.loads(json_path.read_text())
    prev_env = old.get("environment", {})
    merged: dict[str, Any] = {}
    for name in [*REGISTRY, *old.get("benchmarks", {})]:
        if name in merged:
            continue
        if name in results:
            merged[name] = results[name]
        elif name in old.get("benchmarks", {}):
            entry = dict(old["benchmarks"][name])
            entry.setdefault("run", {"commit": prev_env.get("git_commit"), "date_utc": prev_env.get("date_utc"),
                                     "command": old.get("command")})
            merged[name] = entry
    return merged


def write_markdown(path: Path, env: dict[str, Any], results: dict[str, Any], command: str) -> None:
    v = env["versions"]
    lines = [
        "# Benchmarks",
        "",
        f"Command: `{command}`",
        "",
        f"- machine: {machine_line(env)}",
        f"- load average (1/5/15 min) before: {env.get('load_before')}, after: {env.get('load_after')}"
        + (" (the machine was shared with other running work)" if env.get("shared") else ""),
        "- other busy processes at the start: " + ("; ".join(f"`{p}`" for p in env.get("busy_processes") or [])
                                                    or "none seen"),
        "- python " + v["python"] + ", " + ", ".join(f"{k} {val}" for k, val in v.items() if k != "python"),
        f"- date: {env['date_utc']}; git commit {env['git_commit']}"
        + (f" (working tree had uncommitted changes in: {', '.join(env['git_dirty_files'])})"
           if env["git_dirty_files"] else ""),
        f"- BLAS threads limited to {env['blas_threads']}; mode: "
        + ("quick (smoke, few repeats)" if env["quick"] else "full"),
        "",
        *_earlier_runs(env, results),
        "Every figure is a median over repeated runs, with its spread (p5/p95, p25/p75 or p99, as named) as",
        "separate figures; ratios are computed from figures measured in the same run. Figure names carry",
        "their units.",
        "",
        "| bench | figure | value | target | |",
        "|---|---|---:|---:|---|",
    ]
    lines += [f"| {a} | {b} | {c} | {d} | {e} |" for a, b, c, d, e in table_rows(results)]
    notes = [(n, note) for n, e in results.items() for note in e.get("notes", [])]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}: {note}" for n, note in notes]
    lines += ["", "## Run time per bench", ""]
    lines += [f"- {n}: {e['status']}" + (f", {e['seconds']:.1f} s" if "seconds" in e else "")
              + (f" ({e['reason']})" if e.get("reason") else "") for n, e in results.items()]
    path.write_text("\n".join(lines) + "\n")


def _earlier_runs(env: dict[str, Any], results: dict[str, Any]) -> list[str]:
    """Header lines naming the benches that come from an earlier run (``--merge``)."""
    # Every entry carries the run it came from (this run's are stamped before merging): the date tells.
    older = [(n, e["run"]) for n, e in results.items()
             if e.get("run", {}).get("date_utc") not in (None, env["date_utc"])]
    if not older:
        return []
    return ["- from earlier runs (kept by `--merge`; the lines above describe this run only): "
            + "; ".join(f"{n} (commit {str(r.get('commit'))[:12]}, {r.get('date_utc')})" for n, r in older), ""]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m bench", description="Run the benchmark suite.")
    parser.add_argument("--quick", action="store_true",
                        help="fast smoke run (few repeats; about 2 minutes in all, most of it the scene bench's); "
                             f"without --out it writes into {LOCAL_DIR_NAME}/ (git-ignored), never the published "
                             "BENCHMARKS.md")
    parser.add_argument("--only", action="append", default=[], metavar="NAME",
                        help=f"run only these benches (repeat or comma-separate): {', '.join(REGISTRY)}")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="write results.json and BENCHMARKS.md into DIR (default: a full run publishes "
                             f"bench/results.json and ./BENCHMARKS.md; --quick writes {LOCAL_DIR_NAME}/)")
    parser.add_argument("--force", action="store_true",
                        help="publish a full run even if a bench errored (without it such a run writes "
                             f"{LOCAL_DIR_NAME}/ and exits 1)")
    parser.add_argument("--strict", action="store_true", help="exit 1 if a target is missed or a bench errors")
    parser.add_argument("--merge", action="store_true",
                        help="keep the other benches of the existing results.json (each marked with the run it "
                             "came from) and replace only those run now")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--"]:  # ``reactive-dmp bench -- --quick`` passes the separator through
        argv = argv[1:]
    args = parser.parse_args(argv)
    names = [n.strip() for item in args.only for n in item.split(",") if n.strip()]
    unknown = [n for n in names if n not in REGISTRY]
    if unknown:
        parser.error(f"unknown bench {', '.join(unknown)}; choose from {', '.join(REGISTRY)}")
    args.names = names or list(REGISTRY)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    env = environment()
    env["quick"] = bool(args.quick)
    env["load_before"] = load_average()
    env["busy_processes"] = busy_processes()
    print(f"machine: {machine_line(env)}")
    print(f"python {env['versions']['python']}, numpy {env['versions']['numpy']}, "
          f"torch {env['versions']['torch']}; load {env['load_before']}; commit {env['git_commit']}")
    limits = contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_limits

        limits = threadpool_limits(limits=1, user_api="blas")
    except ImportError:  # pragma: no cover - scikit-learn brings threadpoolctl
        env["blas_threads"] = "unlimited (threadpoolctl missing)"
    results: dict[str, Any] = {}
    with limits:
        for name in args.names:
            print(f"[bench] {name} ...", flush=True)
            results[name] = run_one(name, REGISTRY[name], args.quick)
            e = results[name]
            extra = f" {e['seconds']:.1f} s" if "seconds" in e else ""
            print(f"[bench] {name}: {e['status']}{extra}" + (f" - {e['reason']}" if e.get("reason") else ""),
                  flush=True)
    env["load_after"] = load_average()
    cpus = env["cpu_count"] or 1
    env["shared"] = bool(env["load_before"] and max(env["load_before"][0], env["load_after"][0]) > 0.5 * cpus)
    print()
    print_table(results)
    errored = [n for n, e in results.items() if e["status"] == "error"]
    out_dir, refused = args.out, False
    if out_dir is None and args.quick:
        out_dir = ROOT / LOCAL_DIR_NAME
        print(f"\nquick run: writing {out_dir}, not the published BENCHMARKS.md (a full run, or --out DIR)")
    elif out_dir is None and errored and not args.force:
        out_dir, refused = ROOT / LOCAL_DIR_NAME, True
        print(f"\n{', '.join(errored)} errored: writing {out_dir}; the published BENCHMARKS.md and "
              "bench/results.json stay as they were (--force publishes this run anyway)", file=sys.stderr)
    json_path = (out_dir / "results.json") if out_dir else BENCH_DIR / "results.json"
    md_path = (out_dir / "BENCHMARKS.md") if out_dir else ROOT / "BENCHMARKS.md"
    json_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.parent.mkdir(parents=True, exist_ok=True)
    command = "python -m bench" + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    for entry in results.values():
        entry["run"] = {"commit": env["git_commit"], "date_utc": env["date_utc"], "command": command}
    if args.merge:
        results = merge_results(json_path, results)
    json_path.write_text(json.dumps({"environment": env, "command": command, "benchmarks": results},
                                    indent=2, allow_nan=True) + "\n")
    write_markdown(md_path, env, results, command)
    print(f"\nwrote {json_path} and {md_path}")
    if refused:
        return 1
    missed = any(t["pass"] is False for e in results.values() for t in e.get("targets", {}).values())
    return 1 if args.strict and (missed or errored) else 0
