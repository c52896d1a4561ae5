"""``GET /healthz``: liveness (open without a token; says nothing about the rig)."""

from __future__ import annotations

from fastapi import APIRouter

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> dict[str, bool]:
    """``{"ok": true}`` while the server answers."""
    return {"ok": True}
