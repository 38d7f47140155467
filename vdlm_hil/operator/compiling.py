"""The first run after installing compiles the model's numba kernels (~20 s): say so before the
first one compiles, and show a bar that ticks as each kernel is done, instead of a blank terminal.

numba announces every real compilation (not a load from its cache) through its event API: a
"numba:compile" event starts and ends around each dispatcher it compiles, the kernels a kernel
calls nested inside. `KernelCompileProgress` listens to those events while it is open: at the
first one it prints `COMPILE_LINE` and opens a tqdm bar over the model's kernels (every numba
kernel in `plant` that is not inlined into its callers), ticking once per kernel when its first
compilation ends, the kernel being compiled named beside the bar. With a warm cache no event
comes: nothing is printed. The listener is numba's `numba.core.event.register`/`unregister`.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

from numba.core import event

COMPILE_LINE = "compiling the model's kernels once, ~20 s (later runs load them from numba's cache)"
NOT_IN_A_RUN = {"plant.balance_kernel.kinetic_energy"}
"""Kernels no run calls (numba compiles on the first call): the energy of the physics checks
(`plant.dynamics.DamDynamics.kinetic_energy_j`). Left out of the bar, which would stop short of them."""


def model_kernels() -> set[str]:
    """The qualified names of the model's compiled kernels a run compiles: every function a `plant`
    module compiles with numba's `njit` (as a decorator or `njit(...)(f)`), those inlined into their
    callers and those `NOT_IN_A_RUN` left out. Read from the sources, not imported: the first compilation starts while a `plant` module is
    being imported, and importing the others then would re-enter that import."""
    import plant

    names = set()
    root = Path(plant.__file__).parent
    for path in sorted(root.rglob("*.py")):
        module = ".".join(("plant", *path.relative_to(root).with_suffix("").parts)).removesuffix(".__init__")
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef) and any(_is_njit(d) for d in node.decorator_list):
                names.add(f"{module}.{node.name}")
            elif isinstance(node, ast.Call) and _is_njit(node.func) and node.args and isinstance(node.args[0], ast.Name):
                names.add(f"{module}.{node.args[0].id}")  # name = njit(...)(function)
    return names - NOT_IN_A_RUN


def _is_njit(node) -> bool:
    """`njit` or `njit(...)` without inline="always"."""
    if isinstance(node, ast.Call):
        inline = [k for k in node.keywords if k.arg == "inline"]
        if inline and getattr(inline[0].value, "value", None) == "always":
            return False
        node = node.func
    return getattr(node, "id", getattr(node, "attr", None)) == "njit"


def _name(dispatcher) -> str:
    return f"{dispatcher.py_func.__module__}.{dispatcher.py_func.__qualname__}"


class KernelCompileProgress:
    """While open, the line and the bar of the module docstring on `file` (stderr); `close()`
    (also as a context manager) stops listening and removes the bar."""

    def __init__(self, file=None, write=None):
        self.file = file or sys.stderr
        self.write = write or (lambda line: print(line, file=self.file, flush=True))
        self.bar = None
        self.kernels: set[str] = set()
        self.done: set[str] = set()
        self._listener = _Listener(self)
        event.register("numba:compile", self._listener)

    def started(self, name: str) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.write(COMPILE_LINE)
            self.kernels = model_kernels()
            self.bar = tqdm(total=len(self.kernels), desc="compiling", unit="kernel", file=self.file, leave=False)
        if name in self.kernels:
            self.bar.set_postfix_str(name, refresh=True)

    def ended(self, name: str) -> None:
        if self.bar is not None and name in self.kernels and name not in self.done:
            self.done.add(name)
            self.bar.update(1)

    def close(self) -> None:
        if self._listener is not None:
            event.unregister("numba:compile", self._listener)
            self._listener = None
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _Listener(event.Listener):
    """Hands numba's compile events to a `KernelCompileProgress`."""

    def __init__(self, progress: KernelCompileProgress):
        self.progress = progress

    def on_start(self, ev) -> None:
        self.progress.started(_name(ev.data["dispatcher"]))

    def on_end(self, ev) -> None:
        self.progress.ended(_name(ev.data["dispatcher"]))
