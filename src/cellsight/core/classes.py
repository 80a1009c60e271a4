"""Class taxonomies shared by the simulator, the models, the exporters and the cells (one neutral place).

HDD: the 12 part classes of the HDD paper's taxonomy (ids as the simulator labels them in classes.png), plus the screw
and table labels. A ``ClassPreset`` maps label ids to a model's contiguous 0-based classes: ``pallet`` (camshafts),
``hdd-parts`` (the 12 part classes, what the parts model predicts) and ``hdd`` (the 12 parts plus the screw, for
exports that carry every HDD label: ``cellsight export coco|yolo --preset hdd``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

#: The 12 part classes (ids are the values in classes.png). Screws and the table have their own ids after them.
PART_CLASSES = {
    1: "base",             # the bay: die-cast base with cavities (the last part left)
    2: "lid",              # top cover, with its label
    3: "pcb",              # controller board on the underside, chips included
    4: "platter",          # one instance per disk
    5: "spindle_hub",      # motor hub the platters sit on
    6: "clamp",            # platter clamp ring on the hub
    7: "head_stack",       # actuator arm, pivot and voice coil
    8: "actuator_magnet",  # voice-coil magnet and its top plate
    9: "flex_cable",       # flexible ribbon from the head stack to the connector
    10: "parking_ramp",    # plastic ramp at the platter edge
    11: "connector",       # SATA power/data connector
    12: "air_filter",      # recirculation filter
}
SCREW_CLASS, TABLE_CLASS = 13, 14
CLASSES = {0: "background", **PART_CLASSES, SCREW_CLASS: "screw", TABLE_CLASS: "table"}
CLASS_ID = {v: k for k, v in CLASSES.items()}


@dataclass(frozen=True)
class ClassPreset:
    """Named class set: ``class_map`` sim class id -> model class index (0-based, contiguous); ``names`` by index."""

    name: str
    class_map: Mapping[int, int]
    names: tuple[str, ...]


#: Pallet scenes label camshafts with class id 3 (sim/scenes/pallet.py); the model's single class is 0.
PALLET_CLASSES = {3: 0}
PALLET_NAMES = ("camshaft",)
HDD_PART_CLASSES = {cid: i for i, cid in enumerate(sorted(PART_CLASSES))}
HDD_PART_NAMES = tuple(PART_CLASSES[cid] for cid in sorted(PART_CLASSES))
#: The parts (indices 0-11, as hdd-parts) and the screw (index 12).
HDD_ALL_CLASSES = {**HDD_PART_CLASSES, SCREW_CLASS: len(HDD_PART_CLASSES)}
HDD_ALL_NAMES = (*HDD_PART_NAMES, CLASSES[SCREW_CLASS])
PALLET = ClassPreset("pallet", PALLET_CLASSES, PALLET_NAMES)
HDD_PARTS = ClassPreset("hdd-parts", HDD_PART_CLASSES, HDD_PART_NAMES)
HDD = ClassPreset("hdd", HDD_ALL_CLASSES, HDD_ALL_NAMES)
PRESETS = {p.name: p for p in (PALLET, HDD_PARTS, HDD)}
