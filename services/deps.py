"""What a route needs, as FastAPI dependencies: the app's store, runner, settings and field queries
(set on ``app.state`` by :func:`services.app.create_app`), and the caller (from its bearer token)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from services.auth import ApiError, Caller
from services.fields import FieldQueries
from services.runner import Runner
from services.settings import ServiceSettings
from services.store import Store


# The app's parts are read with async functions: an attribute read needs no trip through the thread pool.
async def store(request: Request) -> Store:
    return request.app.state.store


async def runner(request: Request) -> Runner:
    return request.app.state.runner


async def settings(request: Request) -> ServiceSettings:
    return request.app.state.settings


async def queries(request: Request) -> FieldQueries:
    return request.app.state.queries


StoreDep = Annotated[Store, Depends(store)]
RunnerDep = Annotated[Runner, Depends(runner)]
SettingsDep = Annotated[ServiceSettings, Depends(settings)]
QueriesDep = Annotated[FieldQueries, Depends(queries)]


_bearer = HTTPBearer(auto_error=False, description="A token from `trackref3d token create`.")


# A plain def: the token lookup reads the database, so FastAPI runs it in the thread pool.
def caller(records: StoreDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> Caller:
    """The token's caller (401 without a token, or with one the store does not accept)."""
    if credentials is None:
        raise ApiError(
            401,
            "unauthenticated",
            "no bearer token: send 'Authorization: Bearer <token>' (make one with 'trackref3d token create --prefix URI')",
        )
    token = records.token_for_secret(credentials.credentials)
    if token is None:
        raise ApiError(401, "unauthenticated", "the token is not accepted (unknown or revoked)")
    return Caller(token)


#: The caller of a route (401 without a valid token).
Who = Annotated[Caller, Depends(caller)]
