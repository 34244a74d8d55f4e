"""The import graph of ``rllib_ff/`` and ``envs/mpev2/`` has no cycle, between files or between packages.

Built from the source with ``ast`` (nothing is imported): every ``import`` / ``from ... import``
statement counts, also those inside functions (a lazy import is still a dependency), except
those under ``if TYPE_CHECKING:`` (never run) and under ``if __name__ == "__main__":`` (run only
when the file is executed as a program, e.g. ``python -m mpev2.scenarios.spread``, never when it
is imported). A ``from package import name`` where ``name`` is a submodule
counts as an import of that submodule. Package level: a module inside a subpackage
(``rllib_ff/qmix/torch/...``) belongs to its top subpackage (``rllib_ff.qmix``), a module at a
package root (``rllib_ff/evaluation.py``) is its own node, so ``rllib_ff.evaluation`` importing
``rllib_ff.qmix`` while ``rllib_ff.qmix`` imports ``rllib_ff.evaluation`` is a cycle.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"rllib_ff": ROOT / "rllib_ff", "mpev2": ROOT / "envs" / "mpev2"}


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file of the two packages."""
    files = {}
    for pkg, root in PACKAGES.items():
        for path in sorted(root.rglob("*.py")):
            parts = [pkg, *path.relative_to(root).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            files[".".join(parts)] = path
    return files


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _is_main_block(node: ast.If) -> bool:
    test = node.test
    return (
        isinstance(test, ast.Compare)
        and isinstance(test.left, ast.Name)
        and test.left.id == "__name__"
        and any(isinstance(c, ast.Constant) and c.value == "__main__" for c in test.comparators)
    )


def _imports(tree: ast.AST, *, module: str, is_package: bool) -> Iterator[str]:
    """Dotted names a module's code imports (relative imports resolved)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and (_is_type_checking(node) or _is_main_block(node)):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".")
                anchor = anchor[: len(anchor) - node.level + (1 if is_package else 0)]
                base = ".".join([*anchor, base] if base else anchor)
            yield base
            yield from (f"{base}.{alias.name}" for alias in node.names)
        stack.extend(ast.iter_child_nodes(node))


def file_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports."""
    files = module_files()
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        targets = _imports(tree, module=name, is_package=path.name == "__init__.py")
        graph[name] = {t for t in targets if t in files and t != name}
    return graph


def package_of(module: str) -> str:
    """The package-level node of a module (see the module docstring)."""
    parts = module.split(".")
    pkg_root = PACKAGES[parts[0]]
    if len(parts) > 2 and (pkg_root.joinpath(*parts[1:2]) / "__init__.py").is_file():
        return ".".join(parts[:2])
    if len(parts) == 2 and (pkg_root / parts[1] / "__init__.py").is_file():
        return module  # a subpackage's own __init__
    return module


def package_graph(graph: Mapping[str, set[str]]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for src, targets in graph.items():
        node = out.setdefault(package_of(src), set())
        node.update(package_of(t) for t in targets if package_of(t) != package_of(src))
    return out


def find_cycle(graph: Mapping[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a path ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_graph_sees_the_imports_it_must() -> None:
    graph = file_graph()
    assert "rllib_ff.contract" in graph["rllib_ff.qmix.qmix"]
    assert "mpev2.core" in graph["mpev2.pettingzoo_env"]
    assert package_of("rllib_ff.qmix.torch.qmix_torch_learner") == "rllib_ff.qmix"
    assert package_of("rllib_ff.evaluation") == "rllib_ff.evaluation"
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    main_only = ast.parse('if __name__ == "__main__":\n    from mpev2.demo import demo\n')
    assert list(_imports(main_only, module="mpev2.scenarios.spread", is_package=False)) == []


@pytest.mark.parametrize("level", ["files", "packages"])
def test_no_import_cycle(level: str) -> None:
    graph = file_graph()
    if level == "packages":
        graph = package_graph(graph)
    assert find_cycle(graph) is None, f"import cycle between {level}: {' -> '.join(find_cycle(graph))}"


#: The algorithm layer: QMIX, its modules, the connectors, FlickerFusion and the contract they read
#: an env through. None of it may import MPEv2, directly or through another project module.
ALGORITHM_LAYER = (
    "rllib_ff.qmix",
    "rllib_ff.modules",
    "rllib_ff.connectors",
    "rllib_ff.flicker_fusion",
    "rllib_ff.contract",
)


def reachable(graph: Mapping[str, set[str]], start: str) -> dict[str, str]:
    """Every module ``start`` imports, directly or not -> the module that imports it (for the path)."""
    seen: dict[str, str] = {}
    stack = [start]
    while stack:
        node = stack.pop()
        for nxt in graph.get(node, ()):
            if nxt not in seen and nxt != start:
                seen[nxt] = node
                stack.append(nxt)
    return seen


def test_the_algorithm_layer_imports_nothing_of_mpev2() -> None:
    graph = file_graph()
    layer = [m for m in graph if any(m == p or m.startswith(p + ".") for p in ALGORITHM_LAYER)]
    assert "rllib_ff.qmix.torch.qmix_torch_learner" in layer and "rllib_ff.contract" in layer
    for module in layer:
        via = reachable(graph, module)
        for target in via:
            if target.split(".")[0] == "mpev2":
                path = [target]
                while path[-1] != module:
                    path.append(via[path[-1]])
                raise AssertionError(f"{module} imports MPEv2: {' <- '.join(path)}")
    # The check has teeth: an edge added from the layer to MPEv2 is found.
    assert "mpev2.core" in reachable({**graph, "rllib_ff.contract": {"mpev2.core"}}, "rllib_ff.qmix.qmix")


def test_mpev2_produces_the_contracts_keys() -> None:
    """MPEv2 defines its observation keys itself (it needs nothing of rllib_ff); they are the
    contract's, value for value."""
    import mpev2
    from mpev2.core import NO_LAST_ACTION as MPEV2_NO_LAST_ACTION
    from mpev2.pettingzoo_env import TEAM_RETURN as MPEV2_TEAM_RETURN

    from rllib_ff import contract

    names = [k for k in vars(contract.Keys) if k.isupper()]
    assert names and {k: getattr(mpev2.Keys, k) for k in names} == {k: getattr(contract.Keys, k) for k in names}
    assert [k for k in vars(mpev2.Keys) if k.isupper()] == names
    assert (MPEV2_NO_LAST_ACTION, MPEV2_TEAM_RETURN) == (contract.NO_LAST_ACTION, contract.TEAM_RETURN)
    env = mpev2.MPEv2Env({"env": "tag", "domain": "ood2"})
    info = contract.inspect_env(env)  # checks the spaces against the contract
    assert set(env.get_observation_space(info.agent_ids[0]).spaces) == set(contract.Keys.ALL)
