"""The public surface is explicit. (The layers and forbidden imports are import-linter
contracts in ``pyproject.toml``, checked by ``lint-imports`` in CI.)"""

from __future__ import annotations

import importlib

import pytest

import channel_models.errors

PACKAGES = {"fleet_agents", "orchestrator", "channel_models"}


@pytest.mark.parametrize("package", ["fleet_agents", "fleet_agents.errors"])
def test_exported_members_exist(package: str) -> None:
    mod = importlib.import_module(package)
    for name in mod.__all__:
        assert hasattr(mod, name), f"{package}.__all__ lists missing {name}"


def test_every_exception_is_in_the_one_tree() -> None:
    """Every exception class the packages define is declared in channel_models.errors
    and named in its docstring's tree."""
    import pkgutil

    import fleet_agents
    import orchestrator

    tree = channel_models.errors.__doc__ or ""
    for pkg in (fleet_agents, orchestrator, channel_models):
        for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if info.name.endswith("__main__"):
                continue
            mod = importlib.import_module(info.name)
            for name, obj in vars(mod).items():
                ours = isinstance(obj, type) and issubclass(obj, BaseException)
                if ours and obj.__module__.split(".")[0] in PACKAGES:
                    assert obj.__module__ == "channel_models.errors", (
                        f"{info.name}.{name} is declared outside the exception module"
                    )
                    assert name in tree, f"{name} is missing from the documented tree"
