"""What a job is: its states and its record (the runner's, the store's and the API's one type)."""

from __future__ import annotations

from enum import Enum
from typing import Any

from pydantic import BaseModel, Field


class JobState(str, Enum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


class Job(BaseModel):
    id: str
    kind: str = Field(description="move_to, tip_path, retract, calibrate, experiment, tune")
    params: dict[str, Any]
    state: JobState
    progress: float = Field(description="0..1")
    message: str = Field("", description="what it is doing now")
    result: Any = None
    error: str | None = None
    operator: str | None = None
    recording: str | None = Field(None, description="name of its recording")
    created: float = Field(description="s since the epoch")
    started: float | None = None
    finished: float | None = None
