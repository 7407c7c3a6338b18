"""Request dependencies: the per-app state as ``Annotated`` aliases.

They are ``async`` because they only look up objects: FastAPI runs a plain ``def`` dependency
in its thread pool, and each such hop costs more than the lookup.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request

from progvalve_server.config import Settings
from progvalve_server.jobs import EventHub, JobRunner
from progvalve_server.storage import Repository


@dataclass(frozen=True)
class AppState:
    """What the lifespan builds and the routes use."""

    settings: Settings
    repo: Repository
    runner: JobRunner
    hub: EventHub


def _state(request: Request) -> AppState:
    state: AppState = request.app.state.progvalve
    return state


async def get_repo(request: Request) -> Repository:
    return _state(request).repo


async def get_runner(request: Request) -> JobRunner:
    return _state(request).runner


async def get_hub(request: Request) -> EventHub:
    return _state(request).hub


async def get_settings(request: Request) -> Settings:
    return _state(request).settings


RepoDep = Annotated[Repository, Depends(get_repo)]
RunnerDep = Annotated[JobRunner, Depends(get_runner)]
HubDep = Annotated[EventHub, Depends(get_hub)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
