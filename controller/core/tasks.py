"""The walking tasks, in one table for the whole code base.

The paper's task contexts are level ground (LG), ramp ascent (RA) and ramp descent (RD)
on a treadmill; a ramp has a positive incline magnitude (RA walks up it, RD down it).
Every module that names a task takes it from here; the clinical limits on speed,
incline and trial length are configuration (``[clinic]``), not constants.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Final


class Task(enum.StrEnum):
    LG = "LG"
    RA = "RA"
    RD = "RD"


@dataclass(frozen=True)
class TaskInfo:
    task: Task
    title: str
    #: A ramp task needs an incline > 0; level ground needs exactly 0.
    ramp: bool


TASK_TABLE: Final[dict[Task, TaskInfo]] = {
    Task.LG: TaskInfo(Task.LG, "level ground", ramp=False),
    Task.RA: TaskInfo(Task.RA, "ramp ascent", ramp=True),
    Task.RD: TaskInfo(Task.RD, "ramp descent", ramp=True),
}

#: Task names in table order, for choices and validation messages.
TASK_NAMES: Final[tuple[str, ...]] = tuple(t.value for t in Task)


def parse_task(text: str) -> Task:
    try:
        return Task(text)
    except ValueError:
        raise ValueError(f"task must be one of {', '.join(TASK_NAMES)}, got {text!r}") from None
