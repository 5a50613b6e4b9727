//! Generalized advantage estimation on plain slices, one env column at a time.
//!
//! Time-outs bootstrap from the value of the true final observation (`next_values[t]` holds
//! it); terminations never bootstrap; either way the advantage does not flow across the
//! episode boundary.

/// Advantages and returns of one env's rollout.
///
/// * `values[t]`: V(s_t) under the behaviour weights;
/// * `next_values[t]`: V of the state after step t: V(final obs) on a time-out, V(s_{t+1})
///   otherwise (for the last step, the value of the observation the next rollout starts from);
/// * `terminated[t]`: the episode failed at step t (no bootstrap);
/// * `episode_end[t]`: the episode ended at step t (termination or time-out).
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    terminated: &[bool],
    episode_end: &[bool],
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = rewards.len();
    let mut adv = vec![0.0f32; n];
    let mut running = 0.0f32;
    for t in (0..n).rev() {
        let bootstrap = if terminated[t] { 0.0 } else { gamma * next_values[t] };
        let delta = rewards[t] + bootstrap - values[t];
        let carry = if episode_end[t] { 0.0 } else { gamma * lambda * running };
        running = delta + carry;
        adv[t] = running;
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_worked_trajectory_with_a_timeout_and_a_termination() {
        // Steps 0-1 end in a time-out at step 1 (final value 5), step 2 starts a new episode
        // that terminates at step 3. gamma 0.9, lambda 0.5.
        let rewards = [1.0, 2.0, 0.5, -1.0];
        let values = [2.0, 3.0, 1.0, 0.5];
        let next_values = [3.0, 5.0, 0.5, 9.0];
        let terminated = [false, false, false, true];
        let end = [false, true, false, true];
        let (adv, ret) = gae(&rewards, &values, &next_values, &terminated, &end, 0.9, 0.5);
        // t=3: delta = -1 - 0.5 = -1.5 (no bootstrap), adv = -1.5
        // t=2: delta = 0.5 + 0.45 - 1 = -0.05, adv = -0.05 + 0.45 * -1.5 = -0.725
        // t=1: delta = 2 + 4.5 - 3 = 3.5, episode ends: adv = 3.5
        // t=0: delta = 1 + 2.7 - 2 = 1.7, adv = 1.7 + 0.45 * 3.5 = 3.275
        let expected = [3.275, 3.5, -0.725, -1.5];
        for (a, e) in adv.iter().zip(expected) {
            assert!((a - e).abs() < 1e-6, "{adv:?}");
        }
        assert!((ret[0] - 5.275).abs() < 1e-6 && (ret[3] + 1.0).abs() < 1e-6);
    }
}
