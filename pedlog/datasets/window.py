"""The canonical detection window: the window draws, training and export share it; export records it in the model.

The network sees a 72x40 (rows x cols) RGB window. A standing pedestrian in it is 52 px tall from the top of the head
(row 10) to the soles (row 62), centred on column 20. The part targets are the head point (mean of the visible nose,
eye and ear keypoints), and the left and right ankles; for the nominal pedestrian the head point sits at row 13 and the
ankles at row 59, so the head-to-ankle span is 46 px.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pedlog.perception.contract import Margins

WIN_H = 72
WIN_W = 40
STRIDE = 8
PERSON_TOP = 10.0
PERSON_BOTTOM = 62.0
PERSON_HEIGHT = PERSON_BOTTOM - PERSON_TOP
CENTER_X = 20.0
HEAD_Y = 13.0
ANKLE_Y = 59.0
HEAD_TO_ANKLE = ANKLE_Y - HEAD_Y


@dataclass(frozen=True)
class Geometry:
    """A training window: the canonical one above grown by `context` px of the scene on every side.

    The nominal pedestrian keeps its size (52 px) and moves by `context` px down and right, so a verifier trained on
    such windows rescores the first stage's proposals with the scene around them (pedlog.perception.contract,
    ModelContract.context_margins): the top of a sign post above a "head", the ground under the "feet".
    """

    context: int = 0

    @property
    def win_h(self) -> int:
        return WIN_H + 2 * self.context

    @property
    def win_w(self) -> int:
        return WIN_W + 2 * self.context

    @property
    def person_top(self) -> float:
        return PERSON_TOP + self.context

    @property
    def person_bottom(self) -> float:
        return PERSON_BOTTOM + self.context

    @property
    def center_x(self) -> float:
        return CENTER_X + self.context

    @property
    def head_y(self) -> float:
        return HEAD_Y + self.context

    @property
    def ankle_y(self) -> float:
        return ANKLE_Y + self.context


CANONICAL = Geometry()


def geometry_for(margins: Margins) -> Geometry:
    """Return the training geometry whose windows a verifier with these context margins scores (equal on every side)."""
    sides = {margins.top, margins.bottom, margins.left, margins.right}
    if len(sides) != 1:
        msg = f"context margins {margins} differ between sides: pedlog draws windows with the same context on every side"
        raise ValueError(msg)
    return Geometry(sides.pop())
