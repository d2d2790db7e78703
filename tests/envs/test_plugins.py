"""Loading an entry-point group once (`envs.plugins`), as the env and method registries do:
a lookup from inside the loading returns, a failing entry point is left out, once."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from envs.plugins import EntryPointGroup
from tests.orchestrator.helpers import fake_plugin

GROUP_NAME = "hilq.tests.things"


@dataclass(frozen=True)
class Thing:
    """What the group's entry points declare."""

    name: str


class ThingError(RuntimeError):
    """The group's error."""


THINGS: dict[str, str] = {}  # name -> origin
GROUP = EntryPointGroup(GROUP_NAME, Thing, ThingError)


def add(thing: Thing, origin: str) -> None:
    if thing.name in THINGS:
        raise ThingError(f"declares {thing.name!r}, a name already taken")
    THINGS[thing.name] = origin


def lookup() -> tuple[list[str], bool]:
    """What a registry's lookup does: load, then read (and whether loading is under way)."""
    GROUP.load(add)
    return sorted(THINGS), GROUP.loading


def test_a_lookup_while_loading_returns_and_failing_entry_points_are_left_out(
    tmp_path, monkeypatch
):
    site = tmp_path / "site"
    here = "tests.envs.test_plugins"
    fake_plugin(site, "early", GROUP_NAME, "a = things_early:ITEM", "things_early", f"""
        from {here} import Thing, lookup

        SEEN = lookup()  # the loading this import is part of: it must not wait for itself
        ITEM = Thing("early")
    """)  # fmt: skip
    fake_plugin(site, "fails", GROUP_NAME, "b = things_fails:ITEM", "things_fails",
                "raise ImportError('no such dependency')\n")  # fmt: skip
    fake_plugin(site, "other", GROUP_NAME, "c = things_other:ITEMS", "things_other", f"""
        from {here} import Thing

        ITEMS = (Thing("late"), Thing("early"))  # "early" is taken
    """)  # fmt: skip
    fake_plugin(site, "wrong", GROUP_NAME, "d = json:dumps", "things_unused", "")
    monkeypatch.syspath_prepend(str(site))

    with pytest.raises(ThingError) as raised:
        lookup()
    message = str(raised.value)
    assert "the hilq.tests.things entry point 'b' (things_fails:ITEM) failed to load: no such" in (
        message
    )
    assert "entry point 'c' (things_other:ITEMS) declares 'early', a name already taken" in message
    assert "entry point 'd' (json:dumps) must name a Thing or a sequence of them, got" in message
    assert lookup() == (["early", "late"], False)  # raised once; the good ones are kept
    assert THINGS == {"early": "early (things_early:ITEM)", "late": "other (things_other:ITEMS)"}

    import things_early

    assert things_early.SEEN == ([], True)  # returned at once, with what was registered so far
