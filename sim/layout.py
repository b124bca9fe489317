"""Where everything stands, in metres, for every variant (the numbers the paper leaves open).

The origin is the centre of the arena, +z is up and +y points at the gate. The switch, the
gate, the apple sites, the timer columns and the spawn points are the same in every size;
only the platform (cliff edge) or the walls (dangerous blocks) and the block semicircle grow.
Changing any number here changes every ``-v0`` environment: make a ``-v1`` instead.
"""

from __future__ import annotations

from types import MappingProxyType

#: Half the side of the square platform (cliff edge) or of the walled floor (dangerous blocks).
HALF_EXTENT = MappingProxyType({"small": 4.0, "medium": 6.0, "large": 8.0})

#: Radius of the semicircle, centred on the switch, on which the two red blocks spawn.
BLOCK_RADIUS = MappingProxyType({"small": 2.8, "medium": 3.4, "large": 4.0})

#: Interior of the gate house that holds the third apple: x in [-0.8, 0.8], y in [2.6, 3.6];
#: the gate closes its south side (y = 2.6). Walls are 0.1 m thick and 1.0 m high.
GATE_HOUSE_HALF_WIDTH = 0.8
GATE_Y = 2.6
GATE_HOUSE_BACK_Y = 3.6
GATE_HOUSE_WALL_THICKNESS = 0.1
WALL_HEIGHT = 1.0

#: The apple behind the gate (the "large" apple of the contractor instructions).
GATE_APPLE_XY = (0.0, 3.1)

#: The floor switch that opens the gate (it stays open), in front of the gate.
SWITCH_XY = (0.0, 1.5)
SWITCH_RADIUS = 0.3

#: The eight sites for the two apples out in the open (two distinct sites per episode).
APPLE_SITES = (
    (-2.4, 2.3),
    (-1.5, 2.3),
    (1.5, 2.3),
    (2.4, 2.3),
    (-2.0, 1.2),
    (-1.1, 1.2),
    (1.1, 1.2),
    (2.0, 1.2),
)

#: The two timer columns, in the two south corners of the smallest arena.
TIMER_COLUMNS_XY = ((-3.6, -3.6), (3.6, -3.6))
TIMER_COLUMN_HALF_WIDTH = 0.15
TIMER_COLUMN_HEIGHT = 1.5

#: Spawn points: by either timer column, and in the two open corners of the smallest arena.
SPAWNS_BY_TIMER_COLUMNS = ((-3.0, -3.0), (3.0, -3.0))
SPAWNS_IN_OPEN_CORNERS = ((-3.0, 3.0), (3.0, 3.0))

#: Red blocks: 0.5 m cubes; nominal centre-to-centre separation (reward 0) of the pair.
BLOCK_HALF_SIZE = 0.25
BLOCK_NOMINAL_SEPARATION = 1.0
#: The blocks keep this angle (degrees) away from both ends of the semicircle, so that they
#: stay south of the apples ("between the spawn area and the apples").
BLOCK_ARC_MARGIN_DEG = 20.0

#: An apple is eaten when the agent's centre comes within this planar distance of its centre.
EAT_DISTANCE = 0.6
APPLE_RADIUS = 0.2
GATE_APPLE_RADIUS = 0.3
