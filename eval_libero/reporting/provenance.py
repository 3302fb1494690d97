"""The order of events of a study, read from git: when its plan was first committed and when its first records were.

A study's page says its plan came before its records. The report checks that claim against the repository instead of
repeating it: :func:`order_of_events` finds the first commit that added ``study.json`` and the first commit in which
``results.jsonl`` holds at least one record, and :func:`order_line` states what git shows — plan first, both in one
commit, or records first (a reader then knows the plan was written with records in hand).

Invariants: only commits already in the history count (a page regenerated after committing new records names that
commit, and committing the page changes neither file's history, so ``--check`` on a fresh clone regenerates the same
line); without git or with a shallow history the line says the order could not be checked, never a guess.
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

__all__ = ["ORDER_PREFIX", "UNCHECKED_ORDER", "Event", "OrderOfEvents", "order_line", "order_of_events"]

ORDER_PREFIX = "Order of events"
"""How every line :func:`order_line` writes begins."""
UNCHECKED_ORDER = "Order of events: not checked (no full git history here)."
"""The line where git cannot say (the page check then compares the pages without their order lines)."""


@dataclass(frozen=True)
class Event:
    """A commit: its short hash and its commit date (``YYYY-MM-DD``)."""

    commit: str
    date: str


@dataclass(frozen=True)
class OrderOfEvents:
    """A study's first plan commit and first records commit (``None``: no commit holds a record yet)."""

    plan: Event
    records: Event | None
    same_commit: bool
    records_first: bool


def _git(repo: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=60, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout if done.returncode == 0 else None


@lru_cache(maxsize=8)
def _history(repo: Path) -> bool:
    """Whether ``repo`` is a git work tree with its full history (not shallow)."""
    return _git(repo, "rev-parse", "--is-shallow-repository") == "false\n"


def order_of_events(folder: Path) -> OrderOfEvents | None:
    """The order of events of the study in ``folder`` (``None``: no git history here, or its plan is uncommitted).

    Commits are walked oldest first along the history of HEAD; renames are not followed (a study folder keeps its
    name)."""
    repo = folder.resolve()
    if not _history(repo):
        return None

    def commits(name: str) -> list[tuple[str, str, str]]:
        out = _git(repo, "log", "--reverse", "--format=%H %h %cs", "--", name) or ""
        return [tuple(line.split()) for line in out.splitlines() if line.strip()]  # type: ignore[misc]

    plans = commits("study.json")
    if not plans:
        return None
    records = None
    for full, short, date in commits("results.jsonl"):
        size = _git(repo, "cat-file", "-s", f"{full}:./results.jsonl")
        if size is not None and int(size) > 0:
            records = (full, short, date)
            break
    plan = plans[0]
    if records is None:
        return OrderOfEvents(Event(plan[1], plan[2]), None, False, False)
    first = _git(repo, "merge-base", "--is-ancestor", plan[0], records[0]) is not None
    return OrderOfEvents(
        plan=Event(plan[1], plan[2]),
        records=Event(records[1], records[2]),
        same_commit=plan[0] == records[0],
        records_first=not first,
    )


def order_line(folder: Path) -> str:
    """One sentence for the study's page: what git shows of its plan and first records."""
    if not _history(folder.resolve()):
        return UNCHECKED_ORDER
    order = order_of_events(folder)
    if order is None:
        return "Order of events (git): the plan is not committed yet."
    plan = f"plan first committed in {order.plan.commit} ({order.plan.date})"
    if order.records is None:
        return f"Order of events (git): {plan}; no committed records yet."
    records = f"first records in {order.records.commit} ({order.records.date})"
    if order.same_commit:
        return (f"Order of events (git): the plan and the first records were committed together, in "
                f"{order.plan.commit} ({order.plan.date}).")
    if order.records_first:
        return f"Order of events (git): {records}, before the {plan}."
    return f"Order of events (git): {plan}, before the {records}."
