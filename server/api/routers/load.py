"""``GET/POST /api/load``: the hanging load mass; a POST is a load step at the next tick.

On a simulated plant the mass hangs from the pulley; on a real rig (``simulated`` false) the
server cannot hang a mass, so a POST only records the label in the run, and the reply says so.
A POST of the mass already in force changes nothing (``changed: false``: no event, no segment).
"""

from __future__ import annotations

from fastapi import APIRouter

from server.api.deps import PortDep
from server.api.errors import FieldError
from server.api.schemas import LoadIn, LoadOut
from server.port.commands import SetLoad

router = APIRouter(prefix="/api", tags=["load"])


#: The reply's ``note`` on a real rig.
LABEL_ONLY_NOTE = (
    "real rig: the server cannot hang a mass on it; the load is recorded as a label only "
    "(hang the mass by hand)"
)


def _note(simulated: bool) -> str | None:
    return None if simulated else LABEL_ONLY_NOTE


@router.get("/load")
async def get_load(service: PortDep) -> LoadOut:
    """The load mass in force (kg); on a real rig, the label last recorded."""
    st = service.status()
    return LoadOut(mass_kg=st.load_kg, simulated=st.simulated, note=_note(st.simulated))


@router.post("/load")
async def post_load(body: LoadIn, service: PortDep) -> LoadOut:
    """Load step to ``mass_kg``; ``k`` is the first tick with it (None when nothing changed)."""
    try:
        applied = await service.send(SetLoad(body.mass_kg))
    except ValueError as exc:  # a plant with a narrower range than the API's
        raise FieldError("mass_kg", str(exc)) from exc
    v = applied.value
    sim = bool(v["simulated"])
    changed = bool(v["changed"])
    return LoadOut(
        mass_kg=float(v["mass_kg"]),
        k=applied.k if changed else None,
        changed=changed,
        simulated=sim,
        note=_note(sim),
    )
