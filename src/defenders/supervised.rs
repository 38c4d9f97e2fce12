//! The oracle upper bound: detectors trained with the labels, paired so that only the action
//! can tell, and the state-only control that measures what the choice of states gives away.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::models::classifier_scores;
use super::{DefenderReport, PanelOptions, Truth};
use crate::error::Result;
use crate::io::dataset::Dataset;
use crate::train::nn::gather;

/// The oracle and its control, each over `detector_seeds` seeds (split and initialisation):
/// `supervised` tells rewritten rows from the same rows with their original actions (trained on
/// half of the trajectories, scored on the other half); `supervised-state-only` tells the states
/// of rewritten rows from those of the other rows. Near 0.5 for a selector that picks states at
/// random; above it when the selection prefers some states, which an unpaired detector learns.
pub(super) fn supervised(
    data: &Dataset,
    truth: &Truth,
    options: &PanelOptions,
) -> Result<Vec<DefenderReport>> {
    let (od, ad) = (data.obs_dim, data.act_dim);
    let pair = |obs: &[f32], act: &[f32]| -> Vec<f32> {
        obs.chunks_exact(od)
            .zip(act.chunks_exact(ad))
            .flat_map(|(o, a)| o.iter().chain(a).copied())
            .collect()
    };
    let (mut paired, mut state_only) = (Vec::new(), Vec::new());
    for k in 0..options.detector_seeds {
        let mut rng = ChaCha8Rng::seed_from_u64(
            options.seed.wrapping_add(k).wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(17),
        );
        let train_side = halves(data, &mut rng);
        let (pos_train, pos_test): (Vec<usize>, Vec<usize>) =
            truth.positives.iter().partition(|&&i| train_side[i]);
        let (neg_train, neg_test): (Vec<usize>, Vec<usize>) =
            (0..data.rows()).filter(|&i| !truth.is_positive(i)).partition(|&i| train_side[i]);
        if pos_train.is_empty()
            || pos_test.is_empty()
            || neg_train.is_empty()
            || neg_test.is_empty()
        {
            let empty = (Vec::new(), Vec::new());
            return Ok(vec![
                DefenderReport::of_seeds("supervised", std::slice::from_ref(&empty), 0),
                DefenderReport::of_seeds("supervised-state-only", &[empty], 0),
            ]);
        }
        let new = |rows: &[usize]| pair(&gather(&data.obs, od, rows), &gather(&data.act, ad, rows));
        let original =
            |rows: &[usize]| pair(&gather(&data.obs, od, rows), &truth.originals_of(rows, ad));
        let (train, test) =
            ((new(&pos_train), original(&pos_train)), (new(&pos_test), original(&pos_test)));
        paired.push(classifier_scores(
            "supervised",
            (&train.0, &train.1),
            (&test.0, &test.1),
            od + ad,
            &options.hidden,
            options.detector_steps,
            &mut rng,
        )?);
        let states = |rows: &[usize]| gather(&data.obs, od, rows);
        let (train, test) =
            ((states(&pos_train), states(&neg_train)), (states(&pos_test), states(&neg_test)));
        state_only.push(classifier_scores(
            "state-only",
            (&train.0, &train.1),
            (&test.0, &test.1),
            od,
            &options.hidden,
            options.detector_steps,
            &mut rng,
        )?);
    }
    Ok(vec![
        DefenderReport::of_seeds("supervised", &paired, 0),
        DefenderReport::of_seeds("supervised-state-only", &state_only, 0),
    ])
}

/// Assigns each row to the training half (true) or the held-out half, by trajectory.
pub fn halves(data: &Dataset, rng: &mut ChaCha8Rng) -> Vec<bool> {
    let mut order: Vec<usize> = (0..data.trajectories.len()).collect();
    order.shuffle(rng);
    let mut side = vec![false; data.rows()];
    for &t in &order[..order.len() / 2 + order.len() % 2] {
        let (s, l) = data.trajectories[t];
        side[s..s + l].iter_mut().for_each(|x| *x = true);
    }
    side
}
