"""Action layouts: the one place that names what each action dimension means.

Every module that slices an action vector goes through a layout here, never a magic index.
A checkpoint records the layout it was trained on (by name) and refuses another.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class ActionLayout:
    """An ordered list of named fields, each a contiguous block of action dimensions."""

    name: str
    fields: tuple[tuple[str, int], ...]  # (field name, width), in storage order

    @property
    def dim(self) -> int:
        return sum(width for _, width in self.fields)

    def slice(self, field: str) -> slice:
        """The dims of one field, e.g. `EGODEX48.slice("left_wrist_pos")`."""
        start = 0
        for name, width in self.fields:
            if name == field:
                return slice(start, start + width)
            start += width
        raise KeyError(f"layout {self.name!r} has no field {field!r}; fields: {self.field_names}")

    def span(self, first: str, last: str) -> slice:
        """The dims from the start of `first` to the end of `last` (inclusive)."""
        return slice(self.slice(first).start, self.slice(last).stop)

    @property
    def field_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.fields)


HANDS = ("left", "right")
# ARKit fingertip order used by EgoDex and by the egodex48 layout.
FINGERTIPS = ("thumb", "index", "middle", "ring", "little")


def _egodex_hand(side: str) -> tuple[tuple[str, int], ...]:
    # Wrist rotation as the first two columns of its rotation matrix (the continuous 6-D
    # representation of Zhou et al. 2019): no wrap-around, unlike Euler angles or quaternions.
    return (
        (f"{side}_wrist_pos", 3),
        (f"{side}_wrist_rot6d", 6),
        *((f"{side}_{tip}_tip", 3) for tip in FINGERTIPS),
    )


EGODEX48 = ActionLayout("egodex48", _egodex_hand("left") + _egodex_hand("right"))

# Psi-0's joint-space order: hands, arms, torso, then the 8 System-0 commands.
G1_36 = ActionLayout(
    "g1_36",
    (
        ("left_hand", 7),
        ("right_hand", 7),
        ("left_arm", 7),
        ("right_arm", 7),
        ("torso_rpy", 3),  # torso roll, pitch, yaw targets (rad)
        ("base_height", 1),  # m
        ("base_velocity", 3),  # vx (m/s), vy (m/s), yaw rate (rad/s)
        ("target_yaw", 1),  # rad
    ),
)

# The 8 commands System-1 sends to System-0 (DESIGN.md: torso rpy, height, vx, vy, yaw rate,
# target yaw), and the 28 upper-body joint targets System-1 drives directly.
G1_LOCOMOTION_COMMANDS = G1_36.span("torso_rpy", "target_yaw")
G1_UPPER_BODY = G1_36.span("left_hand", "right_arm")

ACTION_LAYOUTS: dict[str, ActionLayout] = {layout.name: layout for layout in (EGODEX48, G1_36)}

# Models pad every embodiment's actions to this width and mask the padding (openpi pads to 32).
MAX_ACTION_DIM = max(layout.dim for layout in ACTION_LAYOUTS.values())


def get_layout(name: str) -> ActionLayout:
    if name not in ACTION_LAYOUTS:
        raise KeyError(f"unknown action layout {name!r}; known: {sorted(ACTION_LAYOUTS)}")
    return ACTION_LAYOUTS[name]
