//! The searches against brute force, far from the origin, with ties and with one trajectory.

use super::scan::Scan;
use super::*;

/// Brute force: rows of other trajectories by distance in the index's standardised space
/// (each state standardised as the index does it, so that equal states tie exactly), ties by row.
fn brute(
    index: &NeighbourIndex,
    obs: &[f32],
    traj: &[u64],
    od: usize,
    q: &[f32],
    exclude: u64,
    k: usize,
) -> Vec<usize> {
    let standardise = |row: &[f32]| standardise(row, &index.inv_std, &index.shift);
    let sq = standardise(q);
    let mut rows: Vec<(f32, usize)> = (0..traj.len())
        .filter(|&r| traj[r] != exclude)
        .map(|r| {
            (
                standardise(&obs[r * od..(r + 1) * od])
                    .iter()
                    .zip(&sq)
                    .fold(0f32, |acc, (a, b)| acc + (a - b) * (a - b)),
                r,
            )
        })
        .collect();
    rows.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    rows.into_iter().take(k).map(|(_, r)| r).collect()
}

#[test]
fn neighbours_are_the_nearest_states_of_other_trajectories() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    for od in [3usize, 11] {
        // Continuous states, then states on a coarse grid (many exact ties, as in data with
        // repeated states): every search gives brute force's rows, ties to the lower row.
        for grid in [None, Some(2.0f32)] {
            let rows = 3000;
            let obs: Vec<f32> = (0..rows * od)
                .map(|i| {
                    let v = rng.random_range(-1.0f32..1.0) * (1 + i % od) as f32;
                    grid.map_or(v, |g| (v * g).round() / g)
                })
                .collect();
            let act: Vec<f32> = (0..rows).map(|r| r as f32).collect();
            // Trajectories of 50 consecutive rows.
            let traj: Vec<u64> = (0..rows).map(|r| (r / 50) as u64).collect();
            let (mean, std) = crate::train::nn::moments(&obs, od);
            for search in std::iter::once(None).chain(SearchKind::ALL.map(Some)) {
                let index = NeighbourIndex::new_using(
                    obs.clone(),
                    act.clone(),
                    traj.clone(),
                    (od, 1),
                    &mean,
                    &std,
                    search,
                )
                .unwrap();
                for target in [0usize, 777, 2999] {
                    let q = &obs[target * od..(target + 1) * od];
                    let found = index.nearest_other(q, traj[target], 20);
                    assert_eq!(found.len(), 20);
                    assert!(found.iter().all(|&r| traj[r] != traj[target]));
                    let expected = brute(&index, &obs, &traj, od, q, traj[target], 20);
                    assert_eq!(
                        found,
                        expected,
                        "od {od}, grid {grid:?}, {}, target {target}",
                        index.search_name()
                    );
                    assert_eq!(index.action(found[0]), &[found[0] as f32]);
                }
            }
        }
    }
}

/// The scan's filter ranks by |x|^2 - 2 q.x, whose rounding grows with the norms: far from the
/// origin (states around 1000, spread 0.01; queries inside and far outside the sample), on a
/// grid (exact ties) and not, both filters return the scalar distance's exact answer.
#[test]
fn the_scan_is_exact_far_from_the_origin_and_with_ties() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    for (dim, rows) in [(11usize, 2001usize), (3, 517)] {
        for grid in [None, Some(0.002f32)] {
            let points: Vec<f32> = (0..rows * dim)
                .map(|_| {
                    let v = rng.random_range(-0.01f32..0.01);
                    1000.0 + grid.map_or(v, |g| (v / g).round() * g)
                })
                .collect();
            let traj: Vec<u64> = (0..rows).map(|r| (r / 7) as u64).collect();
            let scan = Scan::new(&points, dim);
            for (target, shift) in
                [(0usize, 0.0f32), (rows / 2, 0.0), (rows - 1, 0.0), (3, 0.05), (5, -900.0)]
            {
                let q: Vec<f32> =
                    points[target * dim..(target + 1) * dim].iter().map(|v| v + shift).collect();
                let mut expected: Vec<(f32, usize)> = (0..rows)
                    .filter(|&r| traj[r] != traj[target])
                    .map(|r| (scan.distance(&q, r), r))
                    .collect();
                expected.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                let expected: Vec<usize> = expected.into_iter().take(20).map(|(_, r)| r).collect();
                for portable in [false, true] {
                    assert_eq!(
                        scan.nearest_each(&[&q], &[traj[target]], &traj, 20, portable),
                        vec![expected.clone()],
                        "dim {dim}, grid {grid:?}, target {target}, shift {shift}, portable {portable}"
                    );
                }
                assert_eq!(
                    scan.nearest_direct(&q, &traj, traj[target], 20),
                    expected,
                    "direct: dim {dim}, grid {grid:?}, target {target}, shift {shift}"
                );
            }
        }
    }
}

#[test]
fn a_sample_of_one_trajectory_has_no_neighbours_for_it() {
    let index = NeighbourIndex::new(
        vec![0.0, 1.0, 2.0],
        vec![0.0; 3],
        vec![7, 7, 7],
        (1, 1),
        &[1.0],
        &[1.0],
    )
    .unwrap();
    assert!(index.nearest_other(&[0.5], 7, 5).is_empty());
    assert_eq!(index.nearest_other(&[0.5], 8, 5).len(), 3);
    for search in SearchKind::ALL {
        let index = NeighbourIndex::new_using(
            vec![0.0, 1.0, 2.0],
            vec![0.0; 3],
            vec![7, 7, 8],
            (1, 1),
            &[1.0],
            &[1.0],
            Some(search),
        )
        .unwrap();
        assert_eq!(index.nearest_other(&[0.9], 7, 5), vec![2], "{search:?}");
        assert_eq!(index.nearest_other(&[0.9], 8, 5), vec![1, 0], "{search:?}");
    }
}
