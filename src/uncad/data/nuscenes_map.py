"""The nuScenes map expansion as uncad map elements: one spatial index per map location.

Map layers (DESIGN.md §3): dividers = ``road_divider`` + ``lane_divider``; crossings =
``ped_crossing``; boundary = outline of union(``road_segment``, ``lane``); drivable =
``drivable_area``. Geometry comes from the devkit's ``extract_line`` / ``extract_polygon``; the
records are found with our own STRtree because the devkit's ``get_records_in_patch`` misses a
line none of whose *nodes* lies in the patch.

:mod:`uncad.data.nuscenes` builds one :class:`MapIndex` per location of a conversion and asks it
for the map around each scene's ego path.
"""

from __future__ import annotations

import numpy as np
import shapely

from ..scene import MapClass, MapElement
from .real import _line_pieces


# ----------------------------------------------------------------------------------------------
# Map: one spatial index per map location, queried per scene
# ----------------------------------------------------------------------------------------------


class MapIndex:
    """The layers of one ``NuScenesMap`` as shapely geometries with STRtrees (world frame)."""

    def __init__(self, nusc_map) -> None:
        def lines(layer):
            recs = getattr(nusc_map, layer)
            return [r["token"] for r in recs], [nusc_map.extract_line(r["line_token"]) for r in recs]

        def polys(layer):
            recs = getattr(nusc_map, layer)
            return [r["token"] for r in recs], [shapely.make_valid(nusc_map.extract_polygon(r["polygon_token"])) for r in recs]

        div_tok, div_geom, div_layer = [], [], []
        for layer in ("road_divider", "lane_divider"):
            tok, geom = lines(layer)
            keep = [i for i, g in enumerate(geom) if not g.is_empty and g.length > 0]
            div_tok += [tok[i] for i in keep]
            div_geom += [geom[i] for i in keep]
            div_layer += [layer] * len(keep)
        self.dividers = (div_tok, np.array(div_geom, dtype=object), div_layer)
        ped_tok, ped_geom = polys("ped_crossing")
        self.crossings = (ped_tok, np.array(ped_geom, dtype=object))
        rs_tok, rs_geom = polys("road_segment")
        ln_tok, ln_geom = polys("lane")
        self.surface = np.array(rs_geom + ln_geom, dtype=object)
        da = [shapely.make_valid(nusc_map.extract_polygon(t)) for r in nusc_map.drivable_area for t in r["polygon_tokens"]]
        self.drivable = np.array(da, dtype=object)
        self.trees = {
            name: shapely.STRtree(g)
            for name, g in (
                ("dividers", self.dividers[1]),
                ("crossings", self.crossings[1]),
                ("surface", self.surface),
                ("drivable", self.drivable),
            )
        }

    def elements(self, region) -> tuple[list[MapElement], object]:
        """Map elements (world frame) and the drivable area within ``region`` (a shapely polygon)."""
        out: list[MapElement] = []
        tok, geom, layer = self.dividers
        for i in self.trees["dividers"].query(region, predicate="intersects"):
            for k, p in enumerate(_line_pieces(region.intersection(geom[i]))):
                if len(p) >= 2:
                    out.append(MapElement(MapClass.DIVIDER, p, element_id=f"{layer[i]}:{tok[i]}#{k}"))
        tok, geom = self.crossings
        for i in self.trees["crossings"].query(region, predicate="intersects"):
            for k, poly in enumerate(shapely.get_parts(geom[i])):
                if poly.geom_type == "Polygon" and not poly.is_empty:
                    ring = np.asarray(poly.exterior.coords, dtype=np.float64)[:-1, :2]
                    if len(ring) >= 3:
                        out.append(MapElement(MapClass.PED_CROSSING, ring, closed=True, element_id=f"ped_crossing:{tok[i]}#{k}"))
        # Boundary: outline of the union of whole surfaces, *then* clipped (clipping the union
        # first would add the region's edge as a fake boundary).
        idx = self.trees["surface"].query(region, predicate="intersects")
        if len(idx):
            surface = shapely.union_all(self.surface[idx])
            for r, ring in enumerate(shapely.get_rings(shapely.get_parts(surface))):
                pts = np.asarray(ring.coords, dtype=np.float64)[:, :2]
                if region.contains(ring):
                    out.append(MapElement(MapClass.BOUNDARY, pts[:-1], closed=True, element_id=f"boundary:{r}"))
                    continue
                for k, p in enumerate(_line_pieces(region.intersection(ring))):
                    if len(p) >= 2:
                        out.append(MapElement(MapClass.BOUNDARY, p, element_id=f"boundary:{r}#{k}"))
        idx = self.trees["drivable"].query(region, predicate="intersects")
        drivable = None
        if len(idx):
            clipped = shapely.union_all(self.drivable[idx]).intersection(region)
            parts = [g for g in shapely.get_parts(clipped) if g.geom_type == "Polygon" and not g.is_empty]
            drivable = shapely.union_all(parts) if parts else None
            if drivable is not None and drivable.geom_type not in ("Polygon", "MultiPolygon"):
                drivable = None
        return out, drivable


__all__ = ["MapIndex"]
