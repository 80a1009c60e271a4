"""Catalogue of simulated test-tube types with real dimensions (evacuated blood-collection tubes and similar).

Diameter x length in mm follow common tube sizes (12x60 paediatric, 13x75, 13x100, 16x75, 16x100). Cap colours use
the usual clinical colour code; the catalogue deliberately holds the paper's hard cases: look-alike pairs with the
same colour but a different size (serum_red_13x100 / serum_red_16x100), the same size with a close hue
(heparin_green_13x75 / lithium_green_13x75), caps close to a rack colour (fluoride_grey vs a grey rack, plain_white
vs a white rack) and a near-black cap that passive stereo cannot see (esr_black_13x75).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from cellsight.core.errors import UsageError

CAP_STYLES = ("flat", "screw", "raised", "ring")


@dataclass(frozen=True)
class TubeType:
    """A tube type. ``cap_color`` / ``ring_color`` are 8-bit sRGB; ``cap_overlap_mm`` is how far the cap slides over
    the tube's rim, so the cap top stands ``length_mm - cap_overlap_mm + cap_height_mm (+ knob_height_mm)`` above the
    tube bottom."""

    name: str
    diameter_mm: float
    length_mm: float
    cap_style: str
    cap_color: tuple[int, int, int]
    cap_diameter_mm: float
    cap_height_mm: float
    ring_color: tuple[int, int, int] | None = None
    knob_diameter_mm: float = 0.0
    knob_height_mm: float = 0.0
    cap_overlap_mm: float = 6.0

    @property
    def cap_top_mm(self) -> float:
        """Height of the cap's top centre above the tube bottom, along the tube axis."""
        return self.length_mm - self.cap_overlap_mm + self.cap_height_mm + self.knob_height_mm

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


TUBE_TYPES: dict[str, TubeType] = {
    t.name: t
    for t in [
        TubeType("edta_lavender_13x75", 13.0, 75.0, "flat", (150, 100, 180), 15.2, 9.0),
        TubeType("serum_red_13x100", 13.0, 100.0, "screw", (196, 32, 38), 15.6, 11.0),
        TubeType("serum_red_16x100", 16.0, 100.0, "screw", (196, 32, 38), 18.4, 12.0),
        TubeType("heparin_green_13x75", 13.0, 75.0, "raised", (40, 140, 72), 15.2, 8.0, None, 7.0, 2.5),
        TubeType("lithium_green_13x75", 13.0, 75.0, "raised", (62, 150, 56), 15.2, 8.0, None, 7.0, 2.5),
        TubeType("fluoride_grey_13x75", 13.0, 75.0, "flat", (150, 152, 156), 15.2, 9.0),
        TubeType("sst_gold_16x100", 16.0, 100.0, "ring", (222, 172, 40), 18.2, 11.0, (30, 30, 30)),
        TubeType("urine_yellow_16x75", 16.0, 75.0, "flat", (232, 214, 70), 18.0, 10.0),
        TubeType("esr_black_13x75", 13.0, 75.0, "screw", (28, 28, 30), 15.6, 10.0),
        TubeType("plain_white_16x75", 16.0, 75.0, "flat", (236, 236, 230), 18.0, 10.0),
        TubeType("citrate_blue_13x75", 13.0, 75.0, "ring", (70, 140, 215), 15.2, 9.0, (240, 240, 240)),
        TubeType("paed_orange_12x60", 12.0, 60.0, "raised", (240, 120, 36), 14.0, 8.0, None, 6.0, 2.0),
    ]
}


def get_types(names: list[str] | None) -> list[TubeType]:
    """Types by name (all when ``names`` is None); unknown names raise UsageError listing the catalogue."""
    if names is None:
        return list(TUBE_TYPES.values())
    missing = [n for n in names if n not in TUBE_TYPES]
    if missing:
        raise UsageError(f"unknown tube type(s) {', '.join(missing)}; known: {', '.join(TUBE_TYPES)}")
    return [TUBE_TYPES[n] for n in names]
