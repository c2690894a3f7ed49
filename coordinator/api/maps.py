"""The cost map for the web console: ``GET /map`` (its geometry) and ``GET /map.png`` (its
cells as a grey-scale image), so a page can draw the map under the robots in world metres.

The image has one pixel per cell, the map's top row first (cell row ``iy = ny - 1``: the
map's ``y`` grows upwards, an image's rows downwards); cost ``lo`` is white and ``hi`` the
darkest grey (``cost_range``, which always includes 0..max), so what the robots pay is what
looks dark.  It is rendered once per map version and kept on the app; the answer carries the
version as its ETag, so a page that has it is answered 304.
"""

from __future__ import annotations

import io

import numpy as np
from fastapi import APIRouter, Request, Response
from PIL import Image
from pydantic import BaseModel

from robots.model.costmap import CostMap

#: Grey of the costliest cell: dark enough to read as "expensive", light enough that the
#: paths, ellipses and labels drawn over it stay visible.
DARKEST = 70


class MapInfo(BaseModel):
    """Where the map lies in the world, in its own frame: ``width`` × ``height`` cells of
    ``resolution`` m, cell (0, 0)'s lower-left corner at ``origin``; ``version`` names its
    values (the image's ETag); ``cost_range`` is the cost drawn white and darkest."""

    spec: str
    version: str
    width: int
    height: int
    resolution: float
    origin: tuple[float, float]
    yaw: float
    outside_cost: float
    cost_range: tuple[float, float]
    #: Metres: the map's extent, ``origin`` + size.
    extent: tuple[float, float, float, float]
    image: str


def cost_range(cmap: CostMap) -> tuple[float, float]:
    """The costs drawn white and darkest: from min(0, lowest) to the highest cost (or 1 on
    a map of one value, so that a flat free map is white)."""
    lo = min(0.0, float(cmap.values.min()), cmap.outside_cost)
    hi = max(float(cmap.values.max()), cmap.outside_cost)
    return lo, hi if hi > lo else lo + 1.0


def shades(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Grey levels (uint8) of costs: ``lo`` → 255, ``hi`` → :data:`DARKEST`."""
    t = np.clip((values - lo) / (hi - lo), 0.0, 1.0)
    return np.rint(255.0 - t * (255.0 - DARKEST)).astype(np.uint8)


def map_png(cmap: CostMap) -> bytes:
    """The map as a PNG, one grey pixel per cell, top row (largest ``y``) first."""
    lo, hi = cost_range(cmap)
    grey = shades(np.flipud(cmap.values), lo, hi)
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(grey), mode="L").save(out, format="PNG")
    return out.getvalue()


def map_info(cmap: CostMap, spec: str) -> MapInfo:
    ny, nx = cmap.shape
    ox, oy = cmap.origin
    return MapInfo(
        spec=spec,
        version=cmap.version,
        width=nx,
        height=ny,
        resolution=cmap.resolution,
        origin=cmap.origin,
        yaw=cmap.yaw,
        outside_cost=cmap.outside_cost,
        cost_range=cost_range(cmap),
        extent=(ox, oy, ox + nx * cmap.resolution, oy + ny * cmap.resolution),
        image=f"/map.png?v={cmap.version}",
    )


def _cmap(request: Request) -> CostMap:
    return request.app.state.service.cmap


def _png(request: Request, cmap: CostMap) -> bytes:
    """This app's image of ``cmap``, rendered on first use of each map version."""
    state = request.app.state
    cached: tuple[str, bytes] | None = getattr(state, "map_png", None)
    if cached is None or cached[0] != cmap.version:
        cached = state.map_png = (cmap.version, map_png(cmap))
    return cached[1]


router = APIRouter()


@router.get("/map")
async def cost_map(request: Request) -> MapInfo:
    """The cost map's geometry (cells, resolution, origin, version) and where its image is."""
    service = request.app.state.service
    return map_info(service.cmap, service.settings.map)


@router.get(
    "/map.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}, "description": "one grey pixel per cell"},
        304: {"description": "the version named in If-None-Match is the current one"},
    },
)
def cost_map_png(request: Request) -> Response:
    """The cost map as a grey-scale PNG (white: free, dark: costly), top row first."""
    cmap = _cmap(request)
    etag = f'"{cmap.version}"'
    # The versioned URL never changes content, but the answer needs a token: a browser
    # may keep it privately and must ask again (getting a cheap 304) after an hour.
    headers = {"ETag": etag, "Cache-Control": "private, max-age=3600"}
    if etag in request.headers.get("if-none-match", ""):
        return Response(status_code=304, headers=headers)
    return Response(_png(request, cmap), media_type="image/png", headers=headers)
