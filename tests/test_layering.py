"""The data flow is one way: a module imports only modules before it in the flow (design.md)."""
from __future__ import annotations

import ast
import pathlib

PKG = pathlib.Path(__file__).resolve().parent.parent / "vimu_mav"

# Rank in the flow; a module may import modules of lower or equal rank only (equal: siblings of one stage).
RANK = {
    "samples": 0, "rotations": 0, "vecmath": 0, "resume": 0,
    # a leaf utility (atomic writes) that the parameter registry and the shell share
    "fsutil": 0,
    "protocol": 1, "clock": 1, "canbus": 2,
    "sim": 3, "motion": 3, "bno055": 3,
    "calib": 4, "ahrs": 4,
    "align": 5, "noisefloor": 5,
    # the virtual IMU (fusion) and the modules it is split into by subject
    "fusion": 6, "attribution": 6, "magcheck": 6, "imustate": 6, "slowerror": 6, "magref": 6, "weighting": 6,
    "stepcheck": 6,
    "nav": 7,
    "pipeline": 8,
    "params": 9, "mavlink": 9,
    "session": 10,
}
# The I/O shell: may import anything, but no algorithm module may import it.
SHELL = {"sources", "endpoints", "service", "replay", "cli", "config", "sdnotify", "plot", "status",
         "estimate", "calibrate", "__main__", "__init__", "tlog"}
# The session translates the configuration's values into the core's parameters: config is the one shell
# module it may read (it only uses its frozen dataclasses and identity helpers).
CORE_MAY_IMPORT = {"session": {"config"}}
# I/O modules must not import algorithm modules (design.md): sources decode, they do not estimate.
_FUSION = {"fusion", "attribution", "magcheck", "imustate", "slowerror", "magref", "weighting", "stepcheck"}
IO_NO_ALGO = {"sources": {"ahrs", "calib", "align", "nav", "pipeline"} | _FUSION,
              "endpoints": {"ahrs", "calib", "align", "nav", "pipeline", "sim"} | _FUSION}


def _imports(path: pathlib.Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level >= 1 and node.module:
            out.add(node.module.split(".")[0])
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("vimu_mav."):
            out.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("vimu_mav."):
                    out.add(a.name.split(".")[1])
    return out


def test_every_module_is_classified():
    names = {p.stem for p in PKG.glob("*.py")}
    unknown = names - set(RANK) - SHELL
    assert not unknown, f"classify these modules in tests/test_layering.py: {sorted(unknown)}"


def test_imports_follow_the_flow():
    bad = []
    for p in PKG.glob("*.py"):
        me = p.stem
        for dep in _imports(p):
            if me in RANK and dep in SHELL and dep not in CORE_MAY_IMPORT.get(me, ()):
                bad.append(f"{me} (core) imports I/O shell module {dep}")
            elif me in RANK and dep in RANK and RANK[dep] > RANK[me]:
                bad.append(f"{me} (rank {RANK[me]}) imports later stage {dep} (rank {RANK[dep]})")
            elif dep in IO_NO_ALGO.get(me, ()):
                bad.append(f"I/O module {me} imports algorithm module {dep}")
    assert not bad, "\n".join(bad)


def test_core_reads_no_clock():
    """Pure stages take time from the samples only, so replay equals live."""
    offenders = []
    for p in PKG.glob("*.py"):
        if p.stem not in RANK or p.stem in ("sim", "motion", "bno055"):
            continue
        src = p.read_text()
        for needle in ("time.time(", "time.monotonic(", "datetime.now(", "perf_counter("):
            if needle in src:
                offenders.append(f"{p.name}: {needle}")
    assert not offenders, offenders
