"""``GET/PUT /api/reference``: the trajectory, within the rig's angle limit."""

from __future__ import annotations

from fastapi import APIRouter

from pam_control.references import Reference
from server.api.deps import PortDep
from server.api.errors import FieldError
from server.api.schemas import ReferenceIn, ReferenceOut
from server.port.commands import SetReference

router = APIRouter(prefix="/api", tags=["reference"])


def _out(ref: Reference, k: int | None, changed: bool | None = None) -> ReferenceOut:
    return ReferenceOut.model_validate({**ref.to_dict(), "k": k, "changed": changed})


@router.get("/reference")
async def get_reference(service: PortDep) -> ReferenceOut:
    """The reference in force."""
    return _out(service.status().reference, None)


@router.put("/reference")
async def put_reference(body: ReferenceIn, service: PortDep) -> ReferenceOut:
    """Switch the reference from the reply's ``k``, on the run's clock, bumpless.

    The reference already in force again changes nothing (``changed: false``, no event, no
    sample differs). During a run a new one is blended in over ``reference_blend_s`` (0.5 s by
    default), so r, its rate and its acceleration never step.

    The peak (``|offset_deg| + amplitude_deg``, ``1.64 amplitude_deg`` for mixed_sine) must not
    exceed the server's ``theta_limit_deg`` (see ``/api/status``).
    """
    ref = Reference(**body.model_dump())  # ReferenceError -> 422
    limit = service.status().theta_limit_deg
    if ref.peak_deg > limit and ref.kind == "table":
        raise FieldError(
            "table",
            f"the table's peak |offset_deg + r| = {ref.peak_deg:g} deg must be <= "
            f"theta_limit_deg = {limit:g} deg",
        )
    if ref.peak_deg > limit:
        raise FieldError(
            "amplitude_deg",
            f"the reference peak {ref.peak_deg:g} deg (|offset_deg| + "
            f"{'1.64 ' if ref.kind == 'mixed_sine' else ''}amplitude_deg) must be <= "
            f"theta_limit_deg = {limit:g} deg",
        )
    applied = await service.send(SetReference(ref))
    value = applied.value
    return _out(value["reference"], applied.k, bool(value["changed"]))
