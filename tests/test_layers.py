"""The package's layers import downward only, read from the source's own imports (ast).

Every module of ``armcapd`` (and ``drivers/``, installed as ``armcapd.drivers``) belongs to one
room of ``ROOMS``; a module may import its own room and any room listed before it, never one
after it: every import counts, also one inside a function. docs/architecture.md draws the same
rooms. ``import armcapd.client`` (a subscriber's program) brings in neither numba, numpy, the
config nor pyzmq's ZAP machinery (``zmq.auth``): they are most of its start-up time.
"""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the rooms, lowest first: (name, the module prefixes it holds); the longest prefix decides
ROOMS = [
    ("base", ["armcapd.__init__", "armcapd.units", "armcapd.errors", "armcapd.flags", "armcapd.pose",
              "armcapd.wire", "armcapd.sdnotify", "armcapd.still", "armcapd.endpoints"]),
    ("driver contract", ["armcapd.drivers.__init__", "armcapd.drivers.base", "armcapd.drivers.options"]),
    ("config", ["armcapd.config"]),
    ("fusion", ["armcapd.fusion", "armcapd.fusion_kernels", "armcapd.reconstruct"]),
    ("dumps", ["armcapd.dumps", "armcapd.record"]),
    ("synthetic rig", ["armcapd.sim"]),
    ("drivers", ["armcapd.drivers"]),
    ("estimate", ["armcapd.estimate"]),
    ("stream", ["armcapd.stream"]),
    ("pipeline", ["armcapd.pipeline", "armcapd.live_kernel", "armcapd.offline"]),
    ("evaluate", ["armcapd.evaluate"]),
    ("lab", ["armcapd.lab"]),
    ("view", ["armcapd.view"]),
    ("daemon", ["armcapd.daemon"]),
    ("simulated optical take", ["armcapd.sim.vicon"]),
    ("cli", ["armcapd.cli", "armcapd.client", "armcapd.__main__"]),
]


def modules() -> dict[str, Path]:
    """Module name -> source file (a package as ``pkg.__init__``)."""
    out = {}
    for top, folder in (("armcapd", ROOT / "armcapd"), ("armcapd.drivers", ROOT / "drivers")):
        for p in folder.rglob("*.py"):
            out[".".join([top, *p.relative_to(folder).with_suffix("").parts])] = p
    return out


def room(module: str) -> int:
    """The rank of ``module``'s room (the longest prefix that names it or a package above it)."""
    best, rank = -1, None
    for r, (_, prefixes) in enumerate(ROOMS):
        for pre in prefixes:
            if (module == pre or module.startswith(pre + ".")) and len(pre) > best:
                best, rank = len(pre), r
    if rank is None:
        raise KeyError(module)
    return rank


def imports(name: str, path: Path, known: set[str]) -> list[tuple[int, str]]:
    """(line, imported armcapd module) of every import statement in the file."""
    package = name.rsplit(".", 1)[0]   # a package's own __init__ included
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            for a in node.names:   # ``from pkg import mod`` imports pkg.mod
                sub = f"{base}.{a.name}"
                out.append((node.lineno, sub if sub in known or f"{sub}.__init__" in known else base))
    return [(line, m if m in known else f"{m}.__init__") for line, m in out
            if m == "armcapd" or m.startswith("armcapd.")]


def violations(graph: dict[str, list[tuple[int, str]]]) -> list[str]:
    """The imports of ``graph`` (module -> (line, imported module)) that go up a room."""
    bad = []
    for mod, targets in graph.items():
        for line, target in targets:
            if room(target) > room(mod):
                bad.append(f"{mod}:{line} imports {target} ({ROOMS[room(mod)][0]} -> "
                           f"{ROOMS[room(target)][0]}, a room above it)")
    return bad


def graph() -> dict[str, list[tuple[int, str]]]:
    mods = modules()
    known = set(mods)
    return {name: imports(name, path, known) for name, path in mods.items()}


def test_every_module_has_a_room():
    for name in modules():
        room(name)   # KeyError names the module without one


def test_imports_go_downward_only():
    g = graph()
    assert sum(len(v) for v in g.values()) > 200          # the imports were found
    assert violations(g) == []


def test_an_upward_import_is_caught():
    g = graph()
    assert ("armcapd.pose" in {t for _, t in g["armcapd.stream.messages"]})
    assert "armcapd.sim.__init__" in {t for _, t in g["armcapd.drivers.sim"]}   # inside a function
    g["armcapd.pose"] = [(1, "armcapd.stream.messages")]
    g["armcapd.estimate.guided"] = [(2, "armcapd.stream.client")]
    g["armcapd.estimate.rotation"] = [(3, "armcapd.estimate.kernels")]   # one room: allowed
    g["armcapd.stream.messages"] = [(4, "armcapd.pose")]                 # a room below: allowed
    assert violations(g) == [
        "armcapd.pose:1 imports armcapd.stream.messages (base -> stream, a room above it)",
        "armcapd.estimate.guided:2 imports armcapd.stream.client (estimate -> stream, a room above it)"]


def test_relative_imports_resolve():
    g = graph()
    assert "armcapd.estimate.kernels" in {t for _, t in g["armcapd.estimate.estimator"]}   # from . import
    assert "armcapd.drivers.options" in {t for _, t in g["armcapd.drivers.base"]}


def test_the_client_imports_neither_numba_numpy_nor_zmq_auth():
    probe = ("import sys, armcapd.client; "
             "print(' '.join(m for m in ('numba', 'numpy', 'zmq.auth', 'armcapd.config', "
             "'armcapd.estimate', 'armcapd.fusion') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                         check=True)
    assert out.stdout.strip() == ""
