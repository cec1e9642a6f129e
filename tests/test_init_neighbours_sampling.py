"""Reference-view selection, neighbours and the sampling distribution on small arrays."""
import numpy as np

from edgs.init.neighbours import (
    camera_descriptors, camera_distances, farthest_points, nearest_neighbours, select_reference_views,
)
from edgs.init.sampling import pass_mask, sample_pixels, sampling_weights


def _cams(n=30, scale=1.0):
    from edgs.scene.synthetic import make_cameras

    cams = make_cameras(n, 64, 48, seed=1)
    for c in cams:
        c.world_to_camera[:3, 3] *= scale
    return cams


def test_reference_views_budget_and_all_views_when_fewer():
    cams = _cams(30)
    assert select_reference_views(cams, 180) == list(range(30))
    refs = select_reference_views(cams, 10, seed=3)
    assert len(refs) == 10 and len(set(refs)) == 10 and refs == sorted(refs)
    assert select_reference_views(cams, 10, seed=3) == refs  # deterministic
    # both selections spread the references around the ring: azimuth gaps are not tiny
    for method in ("farthest", "kmeans"):
        chosen = select_reference_views(cams, 10, seed=3, method=method)
        az = np.sort([np.arctan2(cams[i].center[1], cams[i].center[0]) for i in chosen])
        gaps = np.diff(np.concatenate([az, az[:1] + 2 * np.pi]))
        assert gaps.max() < 3.5 * (2 * np.pi / 10), method


def _arc(n=25):
    """Cameras along a 90-degree arc facing the origin (a capture with two ends)."""
    from edgs.scene.cameras import Camera, look_at

    out = []
    for i, a in enumerate(np.radians(np.linspace(0.0, 90.0, n))):
        centre = 3.0 * np.array([np.cos(a), np.sin(a), 0.3])
        out.append(Camera(f"v{i}.png", 64, 48, 50.0, 50.0, 32.0, 24.0, look_at(centre, np.zeros(3))))
    return out


def test_farthest_point_references_take_the_ends_of_a_capture_and_fill_the_largest_gaps():
    cams = _arc(25)
    refs = select_reference_views(cams, 5, method="farthest")
    assert refs[0] == 0 and refs[-1] == 24  # both ends
    assert refs == [0, 6, 12, 18, 24]  # evenly spread on the evenly spaced arc
    # the greedy rule against a slow reference: each pick maximises the distance to the nearest earlier pick
    x = np.round(camera_descriptors(cams, "scale_aware"), 9)
    picks = [int(np.argmax(((x - x.mean(0)) ** 2).sum(1)))]
    while len(picks) < 7:
        gap = [min(float(((x[i] - x[j]) ** 2).sum()) for j in picks) for i in range(len(x))]
        picks.append(int(np.argmax(gap)))
    assert farthest_points(x, 7) == sorted(picks)
    # k-means centroids sit inside the clusters: it misses at least one end here
    kmeans = select_reference_views(cams, 5)  # the default
    assert kmeans[0] != 0 or kmeans[-1] != 24


def test_frobenius_distance_is_the_matrix_norm_and_neighbours_are_nearest():
    cams = _cams(12)
    d = camera_distances(cams, "frobenius")
    assert np.isclose(d[2, 5], np.linalg.norm(cams[2].world_to_camera - cams[5].world_to_camera))
    nbs = nearest_neighbours(cams, [0, 4], 3, "frobenius")
    for r, js in nbs.items():
        brute = sorted((k for k in range(12) if k != r), key=lambda k: np.linalg.norm(cams[r].world_to_camera - cams[k].world_to_camera))
        assert js == brute[:3]


def test_scale_aware_distance_is_invariant_to_scene_scale():
    a, b = _cams(16, 1.0), _cams(16, 1000.0)
    np.testing.assert_allclose(camera_distances(a, "scale_aware"), camera_distances(b, "scale_aware"), atol=1e-9)
    assert nearest_neighbours(a, [3], 2) == nearest_neighbours(b, [3], 2)
    assert select_reference_views(a, 5) == select_reference_views(b, 5)
    # the paper's distance is not: at a large scale the translation dominates it
    d_small = camera_distances(_cams(16, 1e-3), "frobenius")
    d_big = camera_distances(b, "frobenius")
    rot = np.array([[np.linalg.norm(x.world_to_camera[:3, :3] - y.world_to_camera[:3, :3]) for y in a] for x in a])
    np.testing.assert_allclose(d_small, rot, atol=1e-2)
    assert np.abs(d_big / 1000 - rot).max() > 0.1


def test_pass_mask_and_uniform_sampling():
    conf = np.array([[0.9, 0.01, 0.9, 0.9, 0.5], [0.0, 0.9, 0.9, 0.9, 0.04]])
    err = np.array([[0.1, 0.1, 5.0, 0.1, 0.1], [0.1, 0.1, 0.1, 9.0, 0.1]])
    usable = np.ones_like(conf, bool)
    usable[0, 4] = False
    p = pass_mask(conf, err, usable, 0.05, 1.0)
    np.testing.assert_array_equal(p, [[True, False, False, True, False], [False, True, True, False, False]])
    assert pass_mask(conf, err, usable, 0.05, 1.0, use_confidence_filter=False)[0, 1]
    assert pass_mask(conf, err, usable, 0.05, 1.0, use_reprojection_filter=False)[0, 2]
    np.testing.assert_array_equal(sampling_weights(p, conf), [1, 1, 1, 1, 0])
    np.testing.assert_allclose(sampling_weights(p, conf, "confidence"), [0.9, 0.9, 0.9, 0.9, 0])


def test_sampling_is_uniform_without_replacement():
    rng = np.random.default_rng(0)
    w = np.zeros(1000)
    w[::2] = 1.0
    counts = np.zeros(1000)
    for _ in range(400):
        idx = sample_pixels(w, 100, rng)
        assert len(idx) == 100 and len(np.unique(idx)) == 100 and np.all(w[idx] > 0)
        counts[idx] += 1
    expected = 400 * 100 / 500
    assert abs(counts[::2].mean() - expected) < 1e-9 and counts[::2].std() < 4 * np.sqrt(expected)
    assert len(sample_pixels(w, 10_000, rng)) == 500  # all passing pixels when fewer than M


def test_confidence_sampling_follows_weights():
    rng = np.random.default_rng(1)
    w = np.concatenate([np.full(500, 0.1), np.full(500, 0.9)])
    hits = np.zeros(1000)
    for _ in range(300):
        hits[sample_pixels(w, 20, rng)] += 1
    ratio = hits[500:].sum() / hits[:500].sum()
    assert 6.5 < ratio < 11.5  # ~9 for draws that rarely exhaust the population
