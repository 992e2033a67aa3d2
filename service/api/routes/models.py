"""``/models``: the model sets a session may name (names and what they hold, never server paths)."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from service.api.deps import ManagerDep

router = APIRouter(tags=["models"])


class ModelSetPublic(BaseModel):
    name: str
    depth: str | None  # the depth model's file name, or null
    flow: str  # the flow model's file name, or "dis"
    description: str


@router.get("/models", operation_id="list_model_sets")
async def list_model_sets(manager: ManagerDep) -> list[ModelSetPublic]:
    return [
        ModelSetPublic(name=ms.name, depth=ms.depth.name if ms.depth else None,
                       flow=ms.flow.name if ms.flow else "dis", description=ms.description)
        for ms in manager.model_sets().values()
    ]
