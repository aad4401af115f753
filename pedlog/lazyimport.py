"""Import a library with some of the modules it imports deferred until their first real use, or one compiled module
without the package around it.

A library whose package imports everything it has (filterpy's __init__ imports every subpackage, and they import
scipy.linalg, scipy.ndimage and scipy.stats: about 2 s) makes its lightest class cost that much. Inside
`deferred_imports(names)`, each named module not yet imported is a stand-in in `sys.modules`: `import a.b as c` and
`from a.b import f` succeed and bind the stand-in, or a proxy of `f` that imports `a.b` and takes its real `f` the
first time it is called or one of its attributes is read. When the block ends the stand-ins leave `sys.modules`, so
whoever imports those modules later gets the real ones; the library keeps its stand-ins and proxies, which from then on
answer with the real module's attributes.

That is exact only if the library uses the deferred names inside functions alone, never while it is being imported:
the caller states that for its library (and a test reads the library's source to hold it). A proxy used during the
block anyway ends the deferral there (the stand-ins leave `sys.modules` and the real module is imported), so the
result is still right, only not faster. Stand-ins do not support `from a.b import *`.

`sys.modules` is shared by every thread: a thread that imports a deferred module while the block runs gets the
stand-in, so the block belongs at module level of a module imported before any worker thread starts.

`extension_alone(name)` is for the other way a package makes one function expensive: scipy.optimize's __init__
imports all of scipy.optimize (1 s) before `from scipy.optimize import linear_sum_assignment` can take a function of
the compiled module scipy.optimize._lsap, which needs only numpy. A compiled module runs none of its package's
__init__ when loaded from its file alone (one that imports its package itself gets it, correct but not faster).
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.machinery
import importlib.util
import sys
import types
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any


class _Deferral:
    """The stand-ins of one `deferred_imports` block, and whether they are still in `sys.modules`."""

    def __init__(self, names: Sequence[str]) -> None:
        self.active = False
        self.standins: dict[str, StandIn] = {}
        for name in names:
            top = name.split(".")[0]
            if name in sys.modules or (top in sys.modules and not isinstance(sys.modules[top], StandIn)):
                continue  # already imported (or its package is, and with it the cost): nothing to save
            self.standins[name] = StandIn(name, self)
        for name, standin in self.standins.items():
            parent, _, child = name.rpartition(".")
            if parent in self.standins:  # `import a.b as c` reads a's attribute b: the stand-in of a.b, not a proxy
                setattr(self.standins[parent], child, standin)

    def start(self) -> None:
        """Put the stand-ins in sys.modules."""
        for name, standin in self.standins.items():
            sys.modules[name] = standin
        self.active = True

    def end(self) -> None:
        """Take the stand-ins (only ours: a real module imported meanwhile stays) out of sys.modules."""
        if not self.active:
            return
        self.active = False
        for name, standin in self.standins.items():
            if sys.modules.get(name) is standin:
                del sys.modules[name]


class StandIn(types.ModuleType):
    """A module in sys.modules while the real one is deferred: its attributes are LazyAttributes, then the real ones."""

    def __init__(self, name: str, deferral: _Deferral) -> None:
        super().__init__(name, f"Stand-in for {name}, imported on first use (pedlog.lazyimport).")
        self._pedlog_deferral = deferral

    def __getattr__(self, attr: str) -> Any:
        """Return a proxy of the attribute while the import is deferred, the real module's attribute afterwards."""
        if attr.startswith("__"):  # the import system probes __path__, __all__, ...: a stand-in has none
            raise AttributeError(attr)
        if self._pedlog_deferral.active:
            return LazyAttribute(self.__name__, attr, self._pedlog_deferral)
        return getattr(real_module(self.__name__, self._pedlog_deferral), attr)

    def __repr__(self) -> str:
        return f"<deferred module {self.__name__!r}>"


class LazyAttribute:
    """A name imported from a deferred module: calling it or reading one of its attributes imports the module."""

    def __init__(self, module: str, attr: str, deferral: _Deferral) -> None:
        self._module = module
        self._attr = attr
        self._deferral = deferral
        self._target: Any = None
        self._resolved = False

    def resolve(self) -> Any:
        """Return the real object this proxy stands for, importing its module the first time."""
        if not self._resolved:
            self._target = getattr(real_module(self._module, self._deferral), self._attr)
            self._resolved = True
        return self._target

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.resolve()(*args, **kwargs)

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__"):
            raise AttributeError(attr)
        return getattr(self.resolve(), attr)

    def __repr__(self) -> str:
        state = repr(self._target) if self._resolved else "not yet imported"
        return f"<lazy {self._module}.{self._attr}: {state}>"

    def __reduce__(self) -> tuple[object, tuple[str, str]]:
        # Pickled (and deep-copied: a filterpy filter holding one) as the real object, found again by name.
        return _real_attribute, (self._module, self._attr)


def _real_attribute(module: str, attr: str) -> Any:
    """Return attribute attr of the real module (what a pickled LazyAttribute becomes)."""
    return getattr(importlib.import_module(module), attr)


def real_module(name: str, deferral: _Deferral) -> types.ModuleType:
    """Import and return the real module `name` (ending the deferral first if its block is still running)."""
    deferral.end()
    module = importlib.import_module(name)
    if isinstance(module, StandIn):  # another block's stand-in: it is that block's to resolve
        msg = f"{name} is deferred by another pedlog.lazyimport block still running; import it after that block"
        raise ImportError(msg)
    return module


@contextlib.contextmanager
def deferred_imports(names: Sequence[str]) -> Iterator[None]:
    """Defer the named modules (dotted names, parents before children) for the imports inside the block."""
    deferral = _Deferral(names)
    deferral.start()
    try:
        yield
    finally:
        deferral.end()


def is_deferred(obj: object) -> bool:
    """Return whether obj is a stand-in module or a proxy of this module (resolved or not)."""
    return isinstance(obj, StandIn | LazyAttribute)


def extension_alone(name: str) -> types.ModuleType | None:
    """Load the compiled module `name` (a.b._c) from its file without importing its packages; None if it is not one.

    The module is not left in sys.modules (nor are its packages put there): a later `import a.b` imports them as
    usual, and Python hands that import the same compiled module again.
    """
    if name in sys.modules:  # imported already, with its packages
        return sys.modules[name]
    top, *middle, leaf = name.split(".")
    try:
        spec = importlib.util.find_spec(top)  # a top-level name is found without being imported
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = Path(folder, *middle, leaf + suffix)
            if not path.is_file():
                continue
            loader = importlib.machinery.ExtensionFileLoader(name, str(path))
            module_spec = importlib.util.spec_from_file_location(name, path, loader=loader)
            if module_spec is None:
                return None
            module = importlib.util.module_from_spec(module_spec)
            loader.exec_module(module)
            if sys.modules.get(name) is module:  # a single-phase module puts itself there; its package is not
                del sys.modules[name]
            return module
    return None
