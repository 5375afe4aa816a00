"""scanner.compiled against the plain numpy / scipy / scikit-image code it stands in for, on seeded random inputs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage, sparse
from scipy.sparse.csgraph import connected_components
from skimage import measure, morphology

from scanner import compiled

from helpers import random_heights


def _masks(seed: int, count: int = 60):
    """Random masks of random sizes (1 px to 50 px a side) and densities, some with thin lines and borders set."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        shape = tuple(int(v) for v in rng.integers(1, 50, 2))
        yield rng.random(shape) < rng.random()


def _heights(seed: int, count: int = 60):
    """Random height maps: rough slopes with steps, some missing pixels."""
    return random_heights(seed, count, largest_px=50, sigma_mm=2.0, missing=0.5)


def _graph_components(heights: np.ndarray, max_jump_mm: float) -> tuple[np.ndarray, int]:
    """The plain reference: a sparse graph of the valid pixels, 8-neighbours joined within the jump, labelled by
    scipy's connected components."""
    valid = np.isfinite(heights)
    ids = np.full(heights.shape, -1, dtype=np.int64)
    ids[valid] = np.arange(valid.sum())
    rows, cols = heights.shape
    edges_a, edges_b = [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, rows - dr), slice(max(0, -dc), cols - max(0, dc)))
        b = (slice(dr, rows), slice(max(0, dc), cols - max(0, -dc)))
        with np.errstate(invalid="ignore"):
            joined = valid[a] & valid[b] & (np.abs(heights[a] - heights[b]) <= max_jump_mm)
        edges_a.append(ids[a][joined])
        edges_b.append(ids[b][joined])
    n_valid = int(valid.sum())
    graph = sparse.coo_matrix((np.ones(sum(e.size for e in edges_a)),
                               (np.concatenate(edges_a), np.concatenate(edges_b))), shape=(n_valid, n_valid))
    n, component = connected_components(graph, directed=False)
    labels = np.zeros(heights.shape, dtype=np.int64)
    labels[valid] = component + 1
    return labels, int(n)


@pytest.mark.parametrize("connectivity", [4, 8])
def test_label_numbers_components_as_skimage_does(connectivity):
    for mask in _masks(1):
        labels, n = compiled.label(mask, connectivity)
        expected = measure.label(mask, connectivity=1 if connectivity == 4 else 2)
        np.testing.assert_array_equal(labels, expected)
        assert n == expected.max()


def test_label_renumbers_opencvs_block_scan_in_raster_order():
    # OpenCV's 8-connected labelling scans 2 x 2 blocks: it numbers the pixel at (1, 0) before the one at (0, 2)
    mask = np.array([[0, 0, 1, 0],
                     [1, 0, 0, 1],
                     [0, 0, 0, 0]], bool)
    _, raw = cv2.connectedComponents(mask.view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    assert raw[1, 0] == 1  # the case the renumbering is for
    labels, n = compiled.label(mask, 8)
    np.testing.assert_array_equal(labels, measure.label(mask, connectivity=2))
    assert n == 2 and labels[0, 2] == 1 and labels[1, 0] == 2


def test_label_of_an_empty_mask_is_all_background():
    labels, n = compiled.label(np.zeros((4, 5), bool))
    assert n == 0 and not labels.any()


@pytest.mark.parametrize("iterations", [1, 2, 4])
def test_dilate_and_erode_repeat_scipys_cross(iterations):
    for mask in _masks(2):
        np.testing.assert_array_equal(compiled.dilate(mask, iterations), ndimage.binary_dilation(mask, iterations=iterations))
        np.testing.assert_array_equal(compiled.erode(mask, iterations), ndimage.binary_erosion(mask, iterations=iterations))


def test_square_dilation_is_skimages_eight_connected_dilation():
    for mask in _masks(3):
        np.testing.assert_array_equal(compiled.dilate(mask, shape="square"),
                                      morphology.dilation(mask, np.ones((3, 3), bool)))


def test_dilate_takes_a_view_of_a_larger_mask():
    mask = np.zeros((20, 20), bool)
    mask[5, 5] = True
    view = mask[2:12, 3:15]  # not contiguous
    np.testing.assert_array_equal(compiled.dilate(view, 2), ndimage.binary_dilation(view, iterations=2))


def test_max_and_min_filters_are_scipys_over_the_3x3_neighbourhood():
    for heights in _heights(4, 20):
        values = np.where(np.isfinite(heights), heights, -np.inf)
        np.testing.assert_array_equal(compiled.max_filter(values),
                                      ndimage.maximum_filter(values, size=3, mode="constant", cval=-np.inf))
        values = np.where(np.isfinite(heights), heights, np.inf)
        np.testing.assert_array_equal(compiled.min_filter(values),
                                      ndimage.minimum_filter(values, size=3, mode="constant", cval=np.inf))


def test_correlate_ring_is_scipys_constant_correlation():
    rng = np.random.default_rng(5)
    for mask in _masks(5):
        weights = rng.integers(0, 64, (3, 3))
        np.testing.assert_array_equal(compiled.correlate_ring(mask, weights),
                                      ndimage.correlate(mask.astype(np.int64), weights, mode="constant", cval=0))


@pytest.mark.parametrize("jump", [0.5, 1.5, 3.0])
def test_label_continuous_is_the_graph_labelling(jump):
    for heights in _heights(6):
        labels, n = compiled.label_continuous(heights, jump)
        expected, expected_n = _graph_components(heights, jump)
        np.testing.assert_array_equal(labels, expected)
        assert n == expected_n


def test_label_continuous_joins_across_a_diagonal_only_within_the_jump():
    heights = np.array([[0.0, 9.0],
                        [9.3, 0.5]])
    labels, n = compiled.label_continuous(heights, 1.0)
    assert n == 2 and labels[0, 0] == labels[1, 1] == 1 and labels[0, 1] == labels[1, 0] == 2
    labels, n = compiled.label_continuous(heights, 0.4)
    assert n == 3 and labels[0, 0] == 1 and labels[0, 1] == labels[1, 0] == 2 and labels[1, 1] == 3


@pytest.mark.parametrize("toward_larger", [True, False])
def test_blocked_along_columns_is_the_whole_array_loop(toward_larger):
    rng = np.random.default_rng(7)
    rise, margin = 0.866, 0.5
    for heights in _heights(8, 40):
        field = np.where(np.isfinite(heights), heights + rng.normal(0, 3, heights.shape), -np.inf)
        z = np.where(np.isfinite(heights), heights, np.inf)
        steps = int(rng.integers(0, 12))
        expected = np.zeros(z.shape, bool)
        for k in range(1, min(steps, len(z) - 1) + 1):
            if toward_larger:
                expected[:-k] |= field[k:] > z[:-k] + k * rise + margin
            else:
                expected[k:] |= field[:-k] > z[k:] + k * rise + margin
        np.testing.assert_array_equal(compiled.blocked_along_columns(field, z, rise, margin, steps, toward_larger),
                                      expected)


def test_bounding_window_holds_the_mask_and_its_margin_within_the_image():
    mask = np.zeros((10, 12), bool)
    mask[3, 4] = mask[6, 9] = True
    assert compiled.bounding_window(mask) == (slice(3, 7), slice(4, 10))
    assert compiled.bounding_window(mask, 2) == (slice(1, 9), slice(2, 12))
    assert compiled.bounding_window(mask, 5) == (slice(0, 10), slice(0, 12))


def test_in_labels_is_isin():
    rng = np.random.default_rng(9)
    labels = rng.integers(0, 7, (15, 20))
    for chosen in ([], [3], [1, 5, 6], [2, 40]):
        np.testing.assert_array_equal(compiled.in_labels(labels, chosen), np.isin(labels, chosen))


def test_packed_masks_count_the_pixels_they_share():
    """pack_bits puts pixel p in bit p % 64 of word p // 64; popcount of two packed masks ANDed is the pixels both
    hold, for any width (here 130 pixels: three words, the last one part full)."""
    from numba import njit

    from scanner.compiled import pack_bits, popcount

    @njit
    def shared_pixels(a, b):
        out = np.zeros((a.shape[0], b.shape[0]), np.int64)
        for i in range(a.shape[0]):
            for j in range(b.shape[0]):
                for w in range(a.shape[1]):
                    out[i, j] += popcount(a[i, w] & b[j, w])
        return out

    rng = np.random.default_rng(7)
    first, second = rng.random((6, 130)) < 0.4, rng.random((5, 130)) < 0.6
    packed = pack_bits(first)
    assert packed.dtype == np.uint64 and packed.shape == (6, 3)
    unpacked = np.unpackbits(packed.view(np.uint8), axis=1, bitorder="little")[:, :130].astype(bool)
    np.testing.assert_array_equal(unpacked, first)
    np.testing.assert_array_equal(shared_pixels(packed, pack_bits(second)), first.astype(int) @ second.T.astype(int))
