"""``GET /api/booth``: the booth's layout and the heights it can serve."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import ContextDep, ReaderDep
from service.schemas import READ_ERRORS, BoothOut
from service.simulated_booth import booth_heights

router = APIRouter(prefix="/api", tags=["booth"], responses=READ_ERRORS)


@router.get("/booth")
def booth(_: ReaderDep, context: ContextDep) -> BoothOut:
    layout = context.backend.booth
    return BoothOut(backend=context.backend.name, reference=layout.reference, rows=[list(row) for row in layout.rows],
                    cube_edge_m=layout.cube_edge_m, heights=booth_heights(context.backend))
