"""The error tree: every `TownError` of every package pickles with its type, fields and message.

Worker processes raise these errors and the parent re-raises them (`multiprocessing` pickles what
a worker raises or sends), so a class that does not survive pickling would reach the parent as
another error, or hang it.
"""

from __future__ import annotations

import copy
import importlib
import inspect
import os
import pickle
import pkgutil
import types
import typing
from pathlib import Path
from typing import Any

import pytest

from schema.errors import DataError, NonFiniteActionError, TownError, UsageError

PACKAGES = ("schema", "town_core", "verifier", "replay", "town_fuzz", "town_cli")


def _import_every_module() -> None:
    for name in PACKAGES:
        package = importlib.import_module(name)
        for module in pkgutil.walk_packages(package.__path__, prefix=f"{name}."):
            importlib.import_module(module.name)


def _subclasses(cls: type[TownError]) -> list[type[TownError]]:
    found: list[type[TownError]] = []
    for sub in cls.__subclasses__():
        found += [sub, *_subclasses(sub)]
    return found


def _overrides() -> dict[str, tuple[Any, ...]]:
    """Constructor arguments the type hints cannot give (a non-empty default), by defining class."""
    from verifier.db import LoadedFile

    committed = (LoadedFile("a.mcap", "ab" * 32, routes=3, steps=4, episodes=1, rows=10, seconds=0.5),)
    return {
        "LoadError": ("cut.mcap", "byte 4096", "the file ends mid-record", committed),
        "NonFiniteActionError": ("ep-3", 12, 1, float("inf")),
        "UnknownNameError": ("renderer", "openvla-of", ["identity", "openvla-oft", "pi05"]),
    }


def _sample(name: str, hint: Any, position: int) -> Any:
    """A value of type `hint` for parameter `name`, distinct per position (so swapped fields show)."""
    if hint is str:
        return f"{name}-{position}"
    if hint is bool:
        return True
    if hint is int:
        return 7 + position
    if hint is float:
        return 0.5 + position
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (list, tuple) and args:
        return origin([_sample(name, args[0], position)])
    if origin in (typing.Union, types.UnionType):
        return _sample(name, args[0], position)
    if origin is os.PathLike or hint is Path:
        return Path(f"{name}-{position}")
    raise LookupError(f"no sample for {name}: {hint}")


def _constructor_args(owner: type[TownError]) -> tuple[Any, ...]:
    overrides = _overrides()
    if owner.__name__ in overrides:
        return overrides[owner.__name__]
    hints = typing.get_type_hints(owner.__init__)
    params = [p for p in inspect.signature(owner.__init__).parameters.values() if p.name != "self"]
    try:
        return tuple(_sample(p.name, hints[p.name], i) for i, p in enumerate(params))
    except (LookupError, KeyError) as err:
        raise AssertionError(f"add constructor arguments for {owner.__qualname__} to _overrides: {err}") from err


def _defining_class(cls: type[TownError]) -> type[BaseException]:
    """The class whose `__init__` builds `cls` (Exception's own when no class of the tree defines one)."""
    return next(c for c in cls.__mro__ if "__init__" in vars(c))


_import_every_module()
TREE: list[type[TownError]] = [TownError, *_subclasses(TownError)]


def test_the_walk_finds_errors_of_every_package() -> None:
    packages = {cls.__module__.split(".")[0] for cls in TREE}
    assert {"schema", "town_core", "verifier", "replay"} <= packages
    names = {cls.__name__ for cls in TREE}
    assert {"DatasetError", "RecomputeError", "LoadError", "SqlError", "NonFiniteActionError"} <= names


def _instance(cls: type[TownError]) -> TownError:
    owner = _defining_class(cls)
    if not issubclass(owner, TownError):
        return cls(f"{cls.__name__}: something went wrong")
    return cls(*_constructor_args(owner))


@pytest.mark.parametrize("cls", TREE, ids=[f"{c.__module__}.{c.__qualname__}" for c in TREE])
def test_every_error_pickles_with_its_type_fields_and_message(cls: type[TownError]) -> None:
    err = _instance(cls)
    err.add_note("raised in a worker")
    for clone in (pickle.loads(pickle.dumps(err)), copy.deepcopy(err)):
        assert type(clone) is cls
        assert str(clone) == str(err) and clone.args == err.args
        assert vars(clone) == vars(err)  # the fields, and the note
        if _defining_class(cls) is not Exception:
            assert any(not k.startswith("__") for k in vars(clone)), "a class with its own __init__ keeps fields"


def test_fields_survive_by_name() -> None:
    err = NonFiniteActionError("ep-3", 12, 1, float("nan"))
    clone = pickle.loads(pickle.dumps(err))
    assert (clone.episode_id, clone.t, clone.index) == ("ep-3", 12, 1) and clone.value != clone.value  # NaN
    assert isinstance(clone, DataError) and not isinstance(clone, UsageError)
    assert str(clone) == "episode ep-3: step t=12: field 'action[1]': expected a finite number, the policy returned nan"
