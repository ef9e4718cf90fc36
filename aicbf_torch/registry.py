"""A tiny name -> object registry behind every ``method=``-style argument, and the options a registered
class declares.

A registered class declares its options by its constructor's keyword parameters (after the arguments every
class of its kind is built with); :func:`select_options` hands it the settings it declares, refuses a
setting it does not take that the user changed, and leaves the checks of the values to the class itself.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterator, Mapping
from typing import Generic, TypeVar

from .exceptions import UnknownNameError

T = TypeVar("T")


class Registry(Generic[T]):
    """Maps names to classes or factories; unknown names raise an error listing valid ones.

    Example:
        >>> ACTIVATIONS = Registry("activation")
        >>> @ACTIVATIONS.register("tanh")
        ... def tanh(x): ...
    """

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._items: dict[str, T] = {}

    def register(self, name: str) -> Callable[[T], T]:
        def decorator(obj: T) -> T:
            self.add(name, obj)
            return obj

        return decorator

    def add(self, name: str, obj: T) -> None:
        if name in self._items:
            raise ValueError(f"{self.kind} {name!r} is already registered")
        self._items[name] = obj

    def get(self, name: str) -> T:
        try:
            return self._items[name]
        except KeyError:
            raise UnknownNameError(
                f"unknown {self.kind} {name!r}; valid {self.kind}s: {', '.join(sorted(self._items))}"
            ) from None

    def names(self) -> list[str]:
        return sorted(self._items)

    def remove(self, name: str) -> T:
        """Unregister ``name`` (e.g. to register it again from a notebook cell run twice); returns what it held."""
        self.get(name)
        return self._items.pop(name)

    def in_order(self) -> list[str]:
        """The names in the order they were registered."""
        return list(self._items)

    def __contains__(self, name: object) -> bool:
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(self._items))


def declared_options(obj: Callable[..., object], fixed: int) -> tuple[set[str], bool]:
    """``(names, open)``: the keyword options the class or factory ``obj`` declares after its first ``fixed``
    construction arguments (a class's ``__init__`` followed up its bases while it passes ``**kwargs`` on), and
    whether it takes any keyword (a ``**kwargs`` that reaches no base declaring it)."""
    if not isinstance(obj, type):
        return _names(list(inspect.signature(obj).parameters.values())[fixed:])
    names: set[str] = set()
    takes_more = False
    for klass in obj.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None or klass is object:
            continue
        found, takes_more = _names(list(inspect.signature(init).parameters.values())[1 + fixed:])
        names |= found
        if not takes_more:
            break
    return names, takes_more


def _names(params: list[inspect.Parameter]) -> tuple[set[str], bool]:
    keyword = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return ({p.name for p in params if p.kind in keyword},
            any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params))


def select_options(kind: str, name: str, obj: Callable[..., object], fixed: int, settings: Mapping[str, object],
                   defaults: Mapping[str, object], extra: Mapping[str, object] | None = None,
                   labels: Mapping[str, str] | None = None, given: tuple[str, ...] = (),
                   strict: bool = True) -> dict[str, object]:
    """The options to construct the registered ``obj`` (``kind`` ``name``) with: of the shared ``settings``
    (option name -> value), those ``obj`` declares (:func:`declared_options`); a shared setting it does not
    declare is dropped at its default and refused otherwise; every entry of ``extra`` (the options only this
    ``obj`` has) must be declared. ``labels`` names each shared option as the user sets it (e.g.
    ``observer.depth``); ``given`` the declared options the caller passes itself (left out of the messages);
    with ``strict=False`` the shared settings are context a class may take or not (undeclared ones are dropped
    whatever their value). The registered class validates the values themselves."""
    from .exceptions import ConfigError

    labels = labels or {}
    names, takes_any = declared_options(obj, fixed)
    takes = ", ".join(sorted(names - set(given))) or "none"
    out: dict[str, object] = {}
    for key, value in settings.items():
        if key in names or takes_any:
            out[key] = value
        elif strict and value != defaults.get(key):
            label = labels.get(key, key)
            raise ConfigError(f"{label} = {value!r} is not an option of {kind} {name!r} (its options: {takes}); "
                              f"leave it at its default {defaults.get(key)!r} or choose a {kind} that takes it")
    for key, value in (extra or {}).items():
        if key in given:
            where = f" from {labels[key]}" if key in labels else ""
            raise ConfigError(f"{key!r} is given to every {kind} by the toolkit{where}; drop it from the options")
        if key in settings:
            raise ConfigError(f"{key!r} is a shared setting of every {kind}; set {labels.get(key, key)} instead of "
                              f"listing it in the options")
        if key not in names and not takes_any:
            raise ConfigError(f"option {key!r} is not an option of {kind} {name!r} (its options: {takes})")
        out[key] = value
    return out
