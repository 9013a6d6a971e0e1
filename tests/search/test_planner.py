import numpy as np
import pytest

from cloudvslam.search.plane import GroundPlane
from cloudvslam.search.planner import SearchPlanner


def planner_on_a_floor(count: int = 400, seed: int = 0) -> tuple[SearchPlanner, np.ndarray]:
    rng = np.random.default_rng(seed)
    positions = np.column_stack(
        [rng.uniform(-5, 5, count), rng.uniform(-3, 3, count), rng.normal(1.2, 0.01, count)]
    )
    # Put some landmarks exactly on the square's edges and inner cell borders.
    positions[:4, :2] = [[1.0, 0.0], [-1.0, 1.0], [1.0 / 3.0, 0.0], [0.0, -1.0 / 3.0]]
    ids = np.arange(100, 100 + count)
    return SearchPlanner(ids, positions, GroundPlane.from_positions(positions, "xy")), positions


def test_nine_parts_cover_the_square_exactly_once():
    planner, positions = planner_on_a_floor()
    center, radius = np.array([0.0, 0.0, 1.2]), 1.0
    tasks = planner.neighbourhood(center, radius)
    assert len(tasks) <= 9 and {task.part for task in tasks} <= set(range(9))
    searched = [landmark_id for task in tasks for landmark_id in task.landmark_ids]
    assert len(searched) == len(set(searched))  # no landmark in two parts
    inside = {
        100 + i for i, (x, y, _) in enumerate(positions) if abs(x) <= radius and abs(y) <= radius
    }
    assert set(searched) == inside  # every landmark of the square, none from outside
    # Independent check of the cell of each landmark: column from x, row from y, thirds of 2r.
    edges = np.array([-1.0, -1.0 / 3.0, 1.0 / 3.0, 1.0 + 1e-12])
    for task in tasks:
        for landmark_id in task.landmark_ids:
            x, y = positions[landmark_id - 100, :2]
            column = int(np.searchsorted(edges, x, side="right") - 1)
            row = int(np.searchsorted(edges, y, side="right") - 1)
            assert task.part == row * 3 + column


def test_excluded_landmarks_are_not_searched_again():
    planner, _ = planner_on_a_floor()
    first = planner.neighbourhood(np.zeros(3), 1.0)
    done = {landmark_id for task in first for landmark_id in task.landmark_ids}
    second = planner.neighbourhood(np.zeros(3), 2.0, exclude=done)
    again = {landmark_id for task in second for landmark_id in task.landmark_ids}
    assert again and not (again & done)


def test_whole_database_split_into_balanced_parts():
    planner, _ = planner_on_a_floor(count=100)
    tasks = planner.whole(9)
    sizes = [len(task.landmark_ids) for task in tasks]
    assert len(tasks) == 9 and sum(sizes) == 100 and max(sizes) - min(sizes) <= 1
    assert sorted(i for task in tasks for i in task.landmark_ids) == list(range(100, 200))
    assert len(planner.whole(500)) == 100  # never more parts than landmarks


def test_pca_ground_plane_finds_the_floor_whatever_axis_is_up():
    rng = np.random.default_rng(4)
    floor = np.column_stack(
        [rng.uniform(-4, 4, 200), rng.normal(0, 0.02, 200), rng.uniform(-2, 2, 200)]
    )
    plane = GroundPlane.from_positions(floor)  # y is up here
    normal = np.cross(plane.axes[0], plane.axes[1])
    assert abs(abs(normal[1]) - 1.0) < 0.01
    assert plane.project(floor).shape == (200, 2)


@pytest.mark.parametrize("mode", ["xy", "xz", "yz"])
def test_explicit_world_planes(mode):
    plane = GroundPlane.from_positions(np.zeros((3, 3)), mode)
    assert plane.axes.shape == (2, 3)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_a_tiny_square_holds_its_landmarks_in_their_cells_and_no_overflow():
    """A square far smaller than the other landmarks' offsets from it (cells of 1e-300 m):
    their quotients overflow any int, and are clipped before the cast, not cast."""
    positions = np.array([[0.0, 0.0, 1.2], [2e-301, -2e-301, 1.2], [5.0, 3.0, 1.2], [-5, -3, 1.2]])
    planner = SearchPlanner(np.arange(4), positions, GroundPlane.from_positions(positions, "xy"))
    tasks = planner.neighbourhood(np.array([0.0, 0.0, 1.2]), 1e-300)
    part_of = {landmark_id: task.part for task in tasks for landmark_id in task.landmark_ids}
    # Offsets 0 and (0.2 r, -0.2 r): the middle cell of the 3 x 3 (thirds of 2r from -r).
    assert part_of == {0: 4, 1: 4}
