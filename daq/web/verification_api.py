"""The console's interim checks: the chart and the banner (``GET /api/checks``), and the check itself
(``POST /api/check``, what ``armcal check`` runs), apart from the rest of the API.

``GET /api/checks`` answers ``{calibration_id, locations, checks: [{created_utc, verdict}],
out_of_control: [line], banner}`` for the calibration in service (``checks`` empty
without one); ``POST /api/check`` (optional body ``{"session_id": N}``) runs the
check on the latest session holding the check poses and answers its result,
``armcal check --json``'s object.  The web console's token is needed as for
every change.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

if TYPE_CHECKING:
    from daq.web.api import Console


class CheckBody(BaseModel):
    """``POST /api/check``: which session holds the check poses (default: the latest)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    session_id: Annotated[int, Field(ge=1)] | None = None


def check_routes(console: Console) -> list[Route]:
    """The two routes, served by the console's store and thread pool."""

    async def checks(request: Request) -> Response:
        def get() -> dict[str, Any]:
            from daq.nightly.check import chart_of, check_locations, out_of_control_since
            from daq.nightly.conformity_pages import banner_html

            store = console.store()
            active = store.active_calibration()
            locations = [{"hole": h, "height_mm": z} for h, z in check_locations(console.settings.station)]
            if active is None:
                return {"calibration_id": None, "locations": locations, "checks": [], "out_of_control": [],
                        "banner": ""}
            lines = out_of_control_since(store, active.id)
            return {"calibration_id": active.id, "locations": locations,
                    "checks": [{"created_utc": when, "verdict": v.to_dict()} for when, v in chart_of(store, active.id)],
                    "out_of_control": lines, "banner": banner_html(lines)}
        return await console._run(get)

    async def run(request: Request) -> Response:
        try:
            raw = await request.body()
            body = CheckBody.model_validate_json(raw) if raw.strip() else CheckBody()
        except ValidationError as err:
            first = err.errors()[0]
            return JSONResponse({"error": {"type": "InputError", "message": f"check: {first['msg']}"}},
                                status_code=400)

        def check() -> dict[str, Any]:
            from daq.nightly.check import run_check

            return run_check(console.store(), console.settings.station, body.session_id).to_dict()
        return await console._run(check)

    return [Route("/api/checks", checks), Route("/api/check", run, methods=["POST"])]
