import numpy as np
import pytest

from scanner.spikes import (SpikeConfig, continuous_components, find_small_blobs, find_spikes,
                            lower_virtual_plane, remove_spikes, spikes_at_top)


def heap(rng, shape=(120, 120)):
    """A floor at 10 mm with a smooth mound whose top is 30 mm, plus sensor noise."""
    rows, cols = np.indices(shape)
    mound = 20.0 * np.exp(-((rows - 60) ** 2 + (cols - 60) ** 2) / (2 * 15.0 ** 2))
    return np.round(10.0 + mound + rng.normal(0, 0.02, shape), 2)


def test_plane_stops_when_more_than_n_pixels_lie_above():
    heights = np.arange(1000, dtype=float).reshape(25, 40) * 0.01
    plane = lower_virtual_plane(heights, max_spike_px=100, step_mm=0.01)
    assert (heights > plane).sum() == 101
    assert (heights > plane + 0.01).sum() == 100


def test_injected_spikes_are_found_and_the_true_top_returned(rng):
    heights = heap(rng)
    true_top = heights.max()
    spiked = heights.copy()
    spike_a = (slice(20, 26), slice(30, 38))     # 48 px, 35 mm above the floor
    spike_b = (slice(80, 84), slice(90, 95))     # 20 px, on the mound's flank
    spiked[spike_a] = 45.0 + rng.normal(0, 0.5, (6, 8))
    spiked[spike_b] += 25.0
    result = remove_spikes(spiked, z_scale_mm=0.01)
    expected = np.zeros(heights.shape, bool)
    expected[spike_a] = expected[spike_b] = True
    np.testing.assert_array_equal(result.spikes, expected)
    # The plane rests where it would on the scene without spikes: N px of the mound poke through it.
    assert result.top_mm == pytest.approx(lower_virtual_plane(heights, 100, 0.01))
    assert (heights > result.top_mm).sum() > 100 >= (heights > result.top_mm + 0.01).sum()
    assert result.top_mm < true_top
    assert np.isnan(result.heights[expected]).all()
    np.testing.assert_array_equal(result.heights[~expected], heights[~expected])


def test_the_real_top_is_not_taken_for_a_spike(rng):
    heights = heap(rng)
    spikes = find_spikes(heights, lower_virtual_plane(heights, 100, 0.01), min_jump_mm=3.0, max_spike_px=100)
    assert not spikes.any()


def test_spike_over_missing_data_is_found(rng):
    heights = heap(rng)
    heights[40:50, 10:20] = np.nan
    heights[44:46, 14:16] = 80.0  # a reflection with no valid neighbours
    result = remove_spikes(heights)
    assert result.spikes[44:46, 14:16].all() and result.spikes.sum() == 4


def test_small_isolated_blobs_are_removed(rng):
    heights = heap(rng)
    heights[100:110, 5:15] = np.nan
    heights[104:106, 9:11] = 11.0  # a 4 px island in a hole
    blobs = find_small_blobs(heights, min_blob_px=20, max_jump_mm=3.0)
    assert blobs.sum() == 4 and blobs[104:106, 9:11].all()


def test_continuous_components_split_at_height_jumps():
    heights = np.full((10, 20), 5.0)
    heights[:, 10:] = 15.0          # a 10 mm step
    heights[0, 0] = np.nan
    labels, n = continuous_components(heights, max_jump_mm=3.0)
    assert n == 2
    assert labels[0, 0] == 0
    assert len(np.unique(labels[:, :10][labels[:, :10] > 0])) == 1
    assert labels[5, 5] != labels[5, 15]


def test_config_n_is_used():
    heights = np.zeros((20, 20)) + 10.0
    heights[0, :5] = 50.0  # 5 px: a spike for N >= 5, the top for N < 5
    assert remove_spikes(heights, config=SpikeConfig(max_spike_px=10)).spikes.sum() == 5
    assert remove_spikes(heights, config=SpikeConfig(max_spike_px=3)).top_mm > 40.0


def test_all_missing_is_refused():
    with pytest.raises(ValueError, match="no valid pixels"):
        lower_virtual_plane(np.full((5, 5), np.nan))


def test_spikes_holding_more_than_n_pixels_together_are_all_found(rng):
    heights = heap(rng)
    blobs = [(slice(5, 13), slice(5, 13)), (slice(100, 108), slice(100, 108)), (slice(5, 12), slice(100, 107))]
    spiked = heights.copy()
    for k, blob in enumerate(blobs):  # 64 + 64 + 49 px: more than N = 100 together, each under it
        spiked[blob] = 60.0 + 2 * k + rng.normal(0, 0.5, spiked[blob].shape)
    result = remove_spikes(spiked)
    expected = np.zeros(heights.shape, bool)
    for blob in blobs:
        expected[blob] = True
    np.testing.assert_array_equal(result.spikes, expected)
    assert result.top_mm == pytest.approx(lower_virtual_plane(heights, 100, 0.01))


def test_lower_virtual_plane_equals_the_sorted_walk_on_random_maps():
    """The plane from the (N+1)-th highest value (a partition) is the plane of the thesis's walk over sorted values."""
    rng = np.random.default_rng(21)
    for _ in range(30):
        heights = np.round(rng.normal(20.0, 5.0, tuple(rng.integers(1, 40, 2))), 2)
        heights[rng.random(heights.shape) < 0.3] = np.nan
        if not np.isfinite(heights).any():
            continue
        n, step = int(rng.integers(1, 120)), 0.01
        values = np.sort(heights[np.isfinite(heights)])[::-1]
        if values.size <= n:
            expected = values[-1]
        else:
            expected = values[0] - (np.floor((values[0] - values[n]) / step) + 1) * step
        assert lower_virtual_plane(heights, n, step) == expected


def test_a_spike_below_the_top_is_found_at_the_top_of_what_is_left(rng):
    heights = heap(rng)
    low = (slice(10, 16), slice(100, 106))          # 36 px, 12 mm above the floor: below the mound's top
    heights[low] = 22.0 + rng.normal(0, 0.3, (6, 6))
    assert not remove_spikes(heights).spikes[low].any()      # the scan's top is the mound's
    labels = continuous_components(heights, SpikeConfig().min_jump_mm)
    left = heights.copy()
    left[np.hypot(*(np.indices(heights.shape) - 60)) < 30] = np.nan   # the mound set aside, its foot left
    spikes, top = spikes_at_top(left, labels, SpikeConfig())
    expected = np.zeros(heights.shape, bool)
    expected[low] = True
    np.testing.assert_array_equal(spikes, expected)
    assert top < 22.0


def test_what_a_part_set_aside_leaves_of_a_surface_is_no_spike(rng):
    heights = heap(rng)
    heights[90:110, 5:25] = 18.0 + rng.normal(0, 0.02, (20, 20))   # a block, 400 px, its sides a jump
    labels = continuous_components(heights, SpikeConfig().min_jump_mm)
    left = heights.copy()
    left[np.hypot(*(np.indices(heights.shape) - 60)) < 45] = np.nan   # the mound set aside...
    left[90:110, 5:25] = np.nan
    left[105:110, 20:25] = heights[105:110, 20:25]                     # ...and all but 25 px of the block
    spikes, top = spikes_at_top(left, labels, SpikeConfig())
    assert not spikes.any() and top < 18.0          # a patch of the whole scan, 400 px: no spike
    cut_off, _ = spikes_at_top(left, continuous_components(left, SpikeConfig().min_jump_mm), SpikeConfig())
    assert cut_off[105:110, 20:25].all()            # (judged by what is left, it would be one)
