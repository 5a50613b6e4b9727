//! History windows for the Transformer and DynaMITE policies.
//!
//! Token t of an env is (o_t, a_{t-1}) with a_{-1} = 0 at an episode start. The window for step
//! t is the L tokens ending at t; tokens of an earlier episode or before the stream are masked.
//! The same `window` function builds the act-time input (from the live stream) and the
//! update-time input (from the stored chunk and its L-1-token prefix), so both are identical.

/// One env's token stream: the L-1 tokens before the chunk, then the chunk's tokens.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct TokenStream {
    /// Raw observations, `len * obs_dim`.
    pub obs: Vec<f32>,
    /// Previous actions, `len * act_dim`.
    pub prev_act: Vec<f32>,
    /// Whether each token is the first of its episode.
    pub first: Vec<bool>,
}

impl TokenStream {
    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.first.len()
    }

    /// Whether the stream is empty.
    pub fn is_empty(&self) -> bool {
        self.first.is_empty()
    }

    /// Appends a token.
    pub fn push(&mut self, obs: &[f32], prev_act: &[f32], first: bool) {
        self.obs.extend_from_slice(obs);
        self.prev_act.extend_from_slice(prev_act);
        self.first.push(first);
    }

    /// The last `keep` tokens (the prefix of the next chunk).
    pub fn tail(&self, keep: usize, obs_dim: usize, act_dim: usize) -> TokenStream {
        let start = self.len().saturating_sub(keep);
        TokenStream {
            obs: self.obs[start * obs_dim..].to_vec(),
            prev_act: self.prev_act[start * act_dim..].to_vec(),
            first: self.first[start..].to_vec(),
        }
    }
}

/// Appends to `obs`, `act` and `mask` the window of `l` tokens ending at token `end` of `stream`.
pub fn window(
    stream: &TokenStream,
    end: usize,
    l: usize,
    dims: (usize, usize),
    obs: &mut Vec<f32>,
    act: &mut Vec<f32>,
    mask: &mut Vec<f32>,
) {
    let (obs_dim, act_dim) = dims;
    // Walk back from `end` to the first token of its episode (or the start of the stream).
    let mut episode_start = end;
    while episode_start > 0 && !stream.first[episode_start] && end - episode_start + 1 < l {
        episode_start -= 1;
    }
    for k in 0..l {
        // Position k of the window holds token end + 1 - l + k.
        let idx = (end + 1 + k).checked_sub(l);
        match idx {
            Some(i) if i >= episode_start => {
                obs.extend_from_slice(&stream.obs[i * obs_dim..(i + 1) * obs_dim]);
                act.extend_from_slice(&stream.prev_act[i * act_dim..(i + 1) * act_dim]);
                mask.push(1.0);
            }
            _ => {
                obs.extend(std::iter::repeat_n(0.0, obs_dim));
                act.extend(std::iter::repeat_n(0.0, act_dim));
                mask.push(0.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_mask_other_episodes_and_the_space_before_the_stream() {
        let mut s = TokenStream::default();
        // Tokens 0..6 with obs = index; an episode starts at token 3.
        for i in 0..6 {
            s.push(&[i as f32], &[10.0 + i as f32], i == 3);
        }
        let (mut o, mut a, mut m) = (vec![], vec![], vec![]);
        window(&s, 2, 4, (1, 1), &mut o, &mut a, &mut m);
        assert_eq!(m, [0.0, 1.0, 1.0, 1.0], "one slot before the stream");
        assert_eq!(o, [0.0, 0.0, 1.0, 2.0]);
        let (mut o, mut a, mut m) = (vec![], vec![], vec![]);
        window(&s, 4, 4, (1, 1), &mut o, &mut a, &mut m);
        assert_eq!(m, [0.0, 0.0, 1.0, 1.0], "tokens of the previous episode are masked");
        assert_eq!(o, [0.0, 0.0, 3.0, 4.0]);
        assert_eq!(a, [0.0, 0.0, 13.0, 14.0]);
    }
}
