"""The house rules of issue 15 that code can check: compiled kernels take data, not argument lists;
a compiled function calls compiled functions of its own module only; no import circles."""

import ast
import importlib
import pathlib
import pkgutil
import types

import numba
import pytest

import uav_formation_env

ROOT = pathlib.Path(__file__).resolve().parents[1]
#: The project's packages (an import circle is looked for among their modules).
PACKAGES = ("uav_formation_env", "baselines", "training")
MAX_ARGS = 8


def _compiled(obj):
    """The Python function behind a numba njit function, ufunc or gufunc (None for anything else)."""
    for path in ("py_func", "_dispatcher.py_func", "gufunc_builder.py_func"):
        f = obj
        for attr in path.split("."):
            f = getattr(f, attr, None)
        if callable(f):
            return f
    return None


def _modules():
    """Every module of uav_formation_env, imported."""
    pkg = uav_formation_env
    return [importlib.import_module(m.name) for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]


def _compiled_functions():
    """(module, qualified name, Python function) of every compiled function defined in uav_formation_env."""
    out = []
    for mod in _modules():
        for obj in list(vars(mod).values()):
            f = _compiled(obj)
            if f is not None and f.__module__ == mod.__name__:
                out.append((mod, f"{mod.__name__}.{f.__name__}", f))
    return out


def too_many_arguments(functions, limit=MAX_ARGS):
    """{name: parameter count} of the functions with more than ``limit`` parameters."""
    counts = {name: f.__code__.co_argcount + f.__code__.co_kwonlyargcount for name, f in functions}
    return {name: c for name, c in counts.items() if c > limit}


def test_no_compiled_function_takes_more_than_8_arguments():
    """Every numba njit function, ufunc and gufunc of the package takes at most 8 parameters: the arrays
    of a kernel come as NamedTuples (the observation kernel took 23, ``_put_item`` 16, the slot arrivals
    12, ``_euler`` 10 and its gufunc 12)."""
    found = _compiled_functions()
    assert len(found) >= 15  # the walk does find the kernels
    assert too_many_arguments((name, f) for _, name, f in found) == {}


def test_the_argument_check_fails_above_8():
    """The check itself: a compiled function of 9 parameters is reported, one of 8 is not."""
    def nine(a, b, c, d, e, f, g, h, i):
        return a

    def eight(a, b, c, d, e, f, g, h):
        return a

    funcs = [(name, _compiled(numba.njit(f))) for name, f in (("nine", nine), ("eight", eight))]
    assert too_many_arguments(funcs) == {"nine": 9}


def test_compiled_functions_call_only_their_own_module():
    """numba's on-disk cache notices edits only to the file that defines a function: a compiled
    function that called a compiled function of another module could run a stale copy of it."""
    pkg = uav_formation_env.__name__
    checked = 0
    for mod, qual, f in _compiled_functions():
        checked += 1
        for name in f.__code__.co_names:
            ref = f.__globals__.get(name)
            assert not (isinstance(ref, types.ModuleType) and ref.__name__.startswith(pkg)), \
                f"{qual} reaches into module {ref.__name__}"
            g = _compiled(ref) if ref is not None else None
            assert g is None or g.__module__ == mod.__name__, f"{qual} calls {g.__module__}.{g.__name__}"
            # a NamedTuple a kernel rebuilds is compiled into it: its fields could go stale the same way
            assert not (isinstance(ref, type) and issubclass(ref, tuple) and ref.__module__.startswith(pkg)
                        and ref.__module__ != mod.__name__), f"{qual} builds {ref.__module__}.{ref.__name__}"
    assert checked >= 15


def _module_name(path: pathlib.Path, root: pathlib.Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root=ROOT, packages=PACKAGES) -> dict[str, set[str]]:
    """{module: the project modules it imports at import time} (module-level ``import`` / ``from``
    statements; imports inside functions run later and make no circle at import)."""
    files = [p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))]
    names = {_module_name(p, root) for p in files}
    graph = {}
    for path in files:
        mod = _module_name(path, root)
        is_pkg = path.name == "__init__.py"
        deps = set()
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: from the module's package, one level up per extra dot
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[:len(base) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module
                # ``from pkg import module`` imports the module; ``from pkg import name``, the package
                deps |= {f"{target}.{a.name}" if f"{target}.{a.name}" in names else target for a in node.names}
        graph[mod] = {d for d in deps if d in names and d != mod}
    return graph


def find_cycle(graph: dict[str, set[str]]):
    """One import circle of ``graph`` as a list of modules (first == last), or None."""
    state = {}

    def visit(m, path):
        state[m] = "open"
        for d in sorted(graph.get(m, ())):
            if state.get(d) == "open":
                return path[path.index(d):] + [d]
            if d not in state:
                found = visit(d, path + [d])
                if found:
                    return found
        state[m] = "done"
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m, [m])
            if found:
                return found
    return None


def test_no_import_circles():
    """No module of uav_formation_env, baselines or training imports, at import time, a module that
    imports it back (directly or round a longer circle)."""
    graph = import_graph()
    assert len(graph) >= 50 and graph["training.cli"]  # the walk does read the packages
    assert find_cycle(graph) is None


@pytest.mark.parametrize("graph, cycle", [({"a": {"b"}, "b": {"c"}, "c": {"a"}}, ["a", "b", "c", "a"]),
                                          ({"a": {"b"}, "b": set()}, None)])
def test_the_circle_check_finds_a_circle(graph, cycle):
    assert find_cycle(graph) == cycle


def test_import_graph_reads_relative_and_package_imports(tmp_path):
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "__init__.py").write_text("from .a import x\n")
    (tmp_path / "p" / "a.py").write_text("from . import b, y\nimport p.c\n\ndef f():\n    from p import z\n")
    (tmp_path / "p" / "b.py").write_text("from .a import x\n")
    (tmp_path / "p" / "c.py").write_text("")
    graph = import_graph(tmp_path, ("p",))
    assert graph == {"p": {"p.a"}, "p.a": {"p", "p.b", "p.c"}, "p.b": {"p.a"}, "p.c": set()}
    assert find_cycle(graph) == ["p", "p.a", "p"]
