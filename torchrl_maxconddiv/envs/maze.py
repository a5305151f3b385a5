"""A 20 x 20 grid maze (the paper's Section 4.2 Maze), its variant with loops,
and its open-grid variant.

The wall layout is generated once, at import, by :func:`make_maze_walls` with the
fixed seed :data:`MAZE_SEED`, using a self-contained pseudo-random generator
(SplitMix64), so it is the same on every machine, Python and NumPy version.
``docs/envs.md`` prints it. The maze with loops (:data:`MAZE_LOOPS_WALLS`, not
in the paper) is the same maze with :data:`MAZE_LOOPS_REMOVED` walls between
two rooms removed, chosen by :func:`make_loop_walls` with the fixed seed
:data:`MAZE_LOOPS_SEED`.
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = [
    "GOAL",
    "LAYOUT_WALLS",
    "MAZE_LOOPS_REMOVED",
    "MAZE_LOOPS_SEED",
    "MAZE_LOOPS_WALLS",
    "MAZE_SEED",
    "MAZE_SIZE",
    "MAZE_WALLS",
    "MOVES",
    "START",
    "MazeEnv",
    "layout_to_text",
    "make_loop_walls",
    "make_maze_walls",
    "path_lengths",
    "shortest_path_length",
]

MAZE_SIZE = 20
MAZE_SEED = 0
#: Walls the maze with loops removes from the perfect maze, and its seed.
MAZE_LOOPS_REMOVED = 20
MAZE_LOOPS_SEED = 1
START = (0, 0)
GOAL = (MAZE_SIZE - 1, MAZE_SIZE - 1)
# action -> (d_row, d_col): 0 up, 1 down, 2 left, 3 right; row 0 is the top.
MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))

_MASK64 = (1 << 64) - 1


class _SplitMix64:
    """SplitMix64 (Steele, Lea and Flood, 2014): a 64-bit generator in a few lines.

    Used instead of :mod:`random` or :mod:`numpy.random` because neither promises
    the same stream forever; the maze must never change.
    """

    def __init__(self, seed: int) -> None:
        self.state = seed & _MASK64

    def next(self) -> int:
        self.state = (self.state + 0x9E3779B97F4A7C15) & _MASK64
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
        return z ^ (z >> 31)

    def below(self, n: int) -> int:
        """An integer in ``[0, n)`` (the modulo bias, < 2**-58, is irrelevant)."""
        return self.next() % n


def make_maze_walls(size: int = MAZE_SIZE, seed: int = MAZE_SEED) -> np.ndarray:
    """Generates a ``size x size`` maze, ``True`` where a cell is a wall.

    1. *Rooms* are the cells with both coordinates even, ``(2 i, 2 j)`` for
       ``0 <= i, j < size / 2``; cells with both coordinates odd are walls, and
       the cell between two neighbouring rooms is a wall until carved.
    2. A randomized depth-first search (recursive backtracker, iterative) from
       room ``(0, 0)`` carves a spanning tree of the rooms: from the room on top
       of the stack, go to a random unvisited neighbour (up/down/left/right) and
       carve the cell between them; with no unvisited neighbour, pop. The
       ``(size - 1) x (size - 1)`` core is then a *perfect* maze: exactly one
       path between any two of its free cells.
    3. The core has an odd side; the last row and column are walls except a
       two-cell pocket: ``(size - 1, size - 2)``, below room
       ``(size - 2, size - 2)``, and the far corner ``(size - 1, size - 1)``
       beside it. The whole layout stays a perfect maze (a tree of free cells),
       every free cell is reachable from ``(0, 0)``, and the far corner is a
       dead end.

    Args:
        size: side of the grid, even and ``>= 2``. Default 20.
        seed: seed of the SplitMix64 generator. Default :data:`MAZE_SEED`.

    Examples:
        >>> walls = make_maze_walls()
        >>> walls.shape, bool(walls[0, 0]), bool(walls[19, 19])
        ((20, 20), False, False)
        >>> int((~walls).sum())
        201
        >>> bool((make_maze_walls(seed=1) != walls).any())
        True
    """
    if size < 2 or size % 2:
        raise ValueError(f"size must be even and >= 2, got {size}.")
    rooms = size // 2
    core = np.ones((size - 1, size - 1), dtype=bool)
    core[::2, ::2] = False  # the rooms
    rng = _SplitMix64(seed)
    visited = np.zeros((rooms, rooms), dtype=bool)
    visited[0, 0] = True
    stack = [(0, 0)]
    while stack:
        i, j = stack[-1]
        options = [
            (i + di, j + dj)
            for di, dj in MOVES
            if 0 <= i + di < rooms
            and 0 <= j + dj < rooms
            and not visited[i + di, j + dj]
        ]
        if not options:
            stack.pop()
            continue
        ni, nj = options[rng.below(len(options))]
        core[i + ni, j + nj] = False  # the cell between (2i, 2j) and (2ni, 2nj)
        visited[ni, nj] = True
        stack.append((ni, nj))
    walls = np.ones((size, size), dtype=bool)
    walls[:-1, :-1] = core
    walls[size - 1, size - 2 :] = False  # the pocket leading to the far corner
    return walls


def layout_to_text(walls: np.ndarray) -> str:
    """The layout as text: ``#`` a wall, ``.`` a free cell, ``S`` start, ``G`` goal.

    Row 0 is the first line, column 0 the first character.
    """
    rows = []
    for r, row in enumerate(walls):
        chars = ["#" if w else "." for w in row]
        if r == START[0]:
            chars[START[1]] = "S"
        if r == walls.shape[0] - 1:
            chars[-1] = "G"
        rows.append("".join(chars))
    return "\n".join(rows)


def make_loop_walls(
    walls: np.ndarray, removed: int = MAZE_LOOPS_REMOVED, seed: int = MAZE_LOOPS_SEED
) -> np.ndarray:
    """A copy of a :func:`make_maze_walls` layout with ``removed`` walls taken out.

    The candidates are the walls of the ``(size - 1) x (size - 1)`` core that
    lie between two rooms (cells with one coordinate odd and the other even,
    see :func:`make_maze_walls`), in row-major order; a partial Fisher-Yates
    shuffle driven by SplitMix64 (``seed``) picks ``removed`` of them. In a
    perfect maze the two rooms on either side of such a wall are already
    connected, so each removed wall adds one free cell and one independent
    cycle: the free cells stay connected, with ``edges = cells - 1 + removed``.

    Examples:
        >>> loops = make_loop_walls(make_maze_walls())
        >>> int((~loops).sum())  # 201 + 20
        221
        >>> bool((loops <= make_maze_walls()).all())  # walls removed, none added
        True
    """
    size = walls.shape[0]
    core = walls[: size - 1, : size - 1]
    rows, cols = np.nonzero(core)
    between = (rows + cols) % 2 == 1  # one odd coordinate: between two rooms
    candidates = list(zip(rows[between].tolist(), cols[between].tolist(), strict=True))
    if not 0 <= removed <= len(candidates):
        raise ValueError(
            f"removed must be in [0, {len(candidates)}] (the walls between two "
            f"rooms), got {removed}."
        )
    rng = _SplitMix64(seed)
    for k in range(removed):  # partial Fisher-Yates: candidates[:removed]
        j = k + rng.below(len(candidates) - k)
        candidates[k], candidates[j] = candidates[j], candidates[k]
    out = walls.copy()
    for row, col in candidates[:removed]:
        out[row, col] = False
    return out


def path_lengths(walls: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    """The fewest moves (:data:`MOVES`) between ``source`` and every cell of
    ``walls`` (moves are symmetric, so to and from are the same): a
    breadth-first search over the free cells; ``-1`` on walls and on cells
    that cannot be reached. ``int64``, shaped like ``walls``.

    Examples:
        >>> path_lengths(np.zeros((3, 3), dtype=bool), (0, 0))[2]
        array([2, 3, 4])
    """
    rows, cols = walls.shape
    distance = np.full(walls.shape, -1, dtype=np.int64)
    distance[source] = 0
    frontier = [tuple(source)]
    while frontier:
        following = []
        for row, col in frontier:
            for d_row, d_col in MOVES:
                cell = (row + d_row, col + d_col)
                if (
                    0 <= cell[0] < rows
                    and 0 <= cell[1] < cols
                    and not walls[cell]
                    and distance[cell] < 0
                ):
                    distance[cell] = distance[row, col] + 1
                    following.append(cell)
        frontier = following
    return distance


def shortest_path_length(
    walls: np.ndarray,
    start: tuple[int, int] = START,
    goal: tuple[int, int] | None = None,
) -> int:
    """The fewest moves (:data:`MOVES`) from ``start`` to ``goal`` (default the
    far corner) through the free cells of ``walls`` (:func:`path_lengths`).

    Raises ``ValueError`` if ``start`` or ``goal`` is a wall or off the grid, or
    if ``goal`` cannot be reached.

    Examples:
        >>> shortest_path_length(np.zeros((20, 20), dtype=bool))  # 19 + 19
        38
    """
    size = walls.shape[0]
    start = tuple(start)
    goal = (size - 1, size - 1) if goal is None else tuple(goal)
    for name, (row, col) in (("start", start), ("goal", goal)):
        if not (0 <= row < size and 0 <= col < size) or walls[row, col]:
            raise ValueError(f"{name} {(row, col)} is not a free cell of the grid.")
    distance = int(path_lengths(walls, start)[goal])
    if distance < 0:
        raise ValueError(f"goal {goal} cannot be reached from start {start}.")
    return distance


MAZE_WALLS = make_maze_walls()
MAZE_WALLS.flags.writeable = False
MAZE_LOOPS_WALLS = make_loop_walls(MAZE_WALLS)
MAZE_LOOPS_WALLS.flags.writeable = False
_OPEN_WALLS = np.zeros((MAZE_SIZE, MAZE_SIZE), dtype=bool)
_OPEN_WALLS.flags.writeable = False
#: The wall mask of each ``MazeEnv`` layout.
LAYOUT_WALLS: dict[str, np.ndarray] = {
    "maze": MAZE_WALLS,
    "loops": MAZE_LOOPS_WALLS,
    "open": _OPEN_WALLS,
}


class MazeEnv(gym.Env[np.ndarray, np.int64]):
    """A reward-free 20 x 20 grid maze (the paper's Section 4.2).

    ## Description

    An agent moves on a 20 x 20 grid of cells from the top-left corner
    ``(0, 0)``; the far corner ``(19, 19)`` is the hardest cell to reach. With
    ``layout="maze"`` the walls are :data:`MAZE_WALLS` (see
    :func:`make_maze_walls`), with ``layout="loops"`` :data:`MAZE_LOOPS_WALLS`
    (the same maze with 20 walls removed, see :func:`make_loop_walls`), with
    ``layout="open"`` there are none.

    ## Action Space

    ``Discrete(4)``: 0 up (row - 1), 1 down (row + 1), 2 left (col - 1),
    3 right (col + 1). A move into a wall or off the grid leaves the agent in
    place.

    ## Observation Space

    ``Box(0, 19, (2,), float32)``: the position ``(row, col)``, integers stored as
    floats (MaxCondDiv's kernels need floating observations).

    ## Rewards

    Always 0: the env is reward-free.

    ## Starting State

    ``(0, 0)``, deterministically (the seed changes nothing).

    ## Episode End

    Never terminated. The registered ids (``MaxCondDiv/Maze-v0``,
    ``MaxCondDiv/MazeLoops-v0``, ``MaxCondDiv/OpenGrid-v0``) truncate after
    1,000 steps (gymnasium's ``TimeLimit``), so the agent is put back at the
    start every 1,000 steps.

    ## Information

    ``info["position"]``: the position as a ``(2,)`` int64 array.

    ## Version History

    * v0: initial version.

    Args:
        layout: ``"maze"`` (default), ``"loops"`` or ``"open"``.
        render_mode: ``None`` or ``"ansi"`` (the layout as text, ``A`` the agent).

    Examples:
        >>> env = MazeEnv()
        >>> obs, info = env.reset(seed=0)
        >>> obs
        array([0., 0.], dtype=float32)
        >>> obs, reward, terminated, truncated, info = env.step(0)  # up: border
        >>> obs, reward, terminated, truncated
        (array([0., 0.], dtype=float32), 0.0, False, False)
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(
        self,
        layout: Literal["maze", "loops", "open"] = "maze",
        render_mode: str | None = None,
    ) -> None:
        if layout not in LAYOUT_WALLS:
            raise ValueError(
                f"layout must be 'maze', 'loops' or 'open', got {layout!r}."
            )
        self.walls = LAYOUT_WALLS[layout]
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or 'ansi', got {render_mode!r}."
            )
        self.layout = layout
        self.render_mode = render_mode
        self.size = MAZE_SIZE
        self.observation_space = spaces.Box(
            0.0, float(MAZE_SIZE - 1), shape=(2,), dtype=np.float32
        )
        self.action_space = spaces.Discrete(len(MOVES))
        self._pos = START

    def _obs(self) -> np.ndarray:
        return np.asarray(self._pos, dtype=np.float32)

    def _info(self) -> dict[str, Any]:
        return {"position": np.asarray(self._pos, dtype=np.int64)}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._pos = START
        return self._obs(), self._info()

    def step(
        self, action: int | np.integer
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = int(action)
        if not 0 <= action < len(MOVES):
            raise ValueError(f"action must be in [0, {len(MOVES)}), got {action}.")
        d_row, d_col = MOVES[action]
        row, col = self._pos[0] + d_row, self._pos[1] + d_col
        if 0 <= row < self.size and 0 <= col < self.size and not self.walls[row, col]:
            self._pos = (row, col)
        return self._obs(), 0.0, False, False, self._info()

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        lines = layout_to_text(self.walls).split("\n")
        row, col = self._pos
        lines[row] = lines[row][:col] + "A" + lines[row][col + 1 :]
        return "\n".join(lines)
