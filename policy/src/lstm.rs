//! A one-layer LSTM with the parameter names and shapes of candle-nn's (and PyTorch's):
//! `weight_ih_l0` `[4H, in]`, `weight_hh_l0` `[4H, H]`, `bias_ih_l0`, `bias_hh_l0` `[4H]`.
//!
//! The input projection of every step is one matrix product (`project_inputs`); the recurrence
//! over the whole sequence is one candle op with its own backpropagation through time
//! (`LstmSequence`). Why: stepping candle's graph costs a dozen small ops per step, each with
//! fresh zeroed buffers, and every slice of a tensor that carries gradients pads a full-size
//! gradient in the backward pass. Profiled on a PPO minibatch (128 sequences x 24 steps), that
//! bookkeeping (element-wise gradient sums, page clearing, memset) took more time than the
//! matrix products. Here a step is one in-place matrix product plus one pass of gate math over
//! buffers allocated once per sequence, and the recurrent weight's gradient is one product over
//! all steps.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use gemm::Parallelism;

use crate::ops::{contiguous, sigmoid, tanh, with_wide_simd};

/// LSTM weights.
#[derive(Debug, Clone)]
pub struct Lstm {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
}

impl Lstm {
    /// An LSTM from `in_dim` to `hidden` under `vb` (values are set by the model's seeded init).
    pub fn new(in_dim: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            w_ih: vb.get((4 * hidden, in_dim), "weight_ih_l0")?,
            w_hh: vb.get((4 * hidden, hidden), "weight_hh_l0")?,
            b_ih: vb.get(4 * hidden, "bias_ih_l0")?,
            b_hh: vb.get(4 * hidden, "bias_hh_l0")?,
        })
    }

    /// The input part of the gate pre-activations, biases included: `[.., in]` -> `[.., 4H]`.
    pub fn project_inputs(&self, x: &Tensor) -> Result<Tensor> {
        let layer = candle_nn::Linear::new(self.w_ih.clone(), Some((&self.b_ih + &self.b_hh)?));
        crate::ops::linear(&layer, x)
    }

    /// Runs the recurrence over time-major inputs `x` `[T, B, in]` from the state `(h0, c0)`
    /// (`[B, H]` each); `keep` `[T * B]` is 0 where an episode starts at step t (the state
    /// entering that step is zeroed) and 1 elsewhere. Returns every step's hidden state
    /// `[T * B, H]` (row t * B + b) and the final `(h, c)`.
    pub fn sequence(&self, x: &Tensor, h0: &Tensor, c0: &Tensor, keep: Vec<f32>) -> Result<LstmOutput> {
        let (t_len, b, _) = x.dims3()?;
        if keep.len() != t_len * b {
            candle_core::bail!("lstm: {} keep flags for {t_len} steps x {b} sequences", keep.len());
        }
        let projected = self.project_inputs(x)?.contiguous()?;
        let state0 = Tensor::cat(&[h0, c0], 1)?.contiguous()?;
        let op = LstmSequence {
            keep,
            steps: t_len,
            cache: Mutex::new(None),
        };
        let out = projected.apply_op3(&self.w_hh, &state0, op)?;
        Ok(LstmOutput {
            hidden: out.narrow(0, 0, t_len * b)?,
            h: out.narrow(0, (t_len - 1) * b, b)?,
            c: out.narrow(0, t_len * b, b)?,
        })
    }
}

/// What `Lstm::sequence` returns.
#[derive(Debug)]
pub struct LstmOutput {
    /// Hidden state after every step, `[T * B, H]`, time-major (row t * B + b).
    pub hidden: Tensor,
    /// The final hidden state `[B, H]`.
    pub h: Tensor,
    /// The final cell state `[B, H]`.
    pub c: Tensor,
}

/// The recurrence as one op: inputs are the projected inputs `[T, B, 4H]` (gates i, f, g, o),
/// the recurrent weight `[4H, H]` and the initial state `[B, 2H]` (h then c); the output is
/// `[(T + 1) * B, H]`: every step's h, then the final c.
struct LstmSequence {
    /// `[T * B]`: 0 where the state entering step t is zeroed.
    keep: Vec<f32>,
    steps: usize,
    /// The forward pass's activations, taken by the backward pass (recomputed if absent).
    cache: Mutex<Option<Activations>>,
}

/// Per-step activations of one forward pass, rows t * B + b.
struct Activations {
    /// Activated gates (sigmoid i, sigmoid f, tanh g, sigmoid o), `[T * B, 4H]`.
    gates: Vec<f32>,
    /// The (masked) hidden and cell states entering each step, `[T * B, H]`.
    h_in: Vec<f32>,
    c_in: Vec<f32>,
    /// tanh of each step's new cell state, `[T * B, H]`.
    tanh_c: Vec<f32>,
}

/// Sizes of one sequence: steps, batch, hidden width.
#[derive(Clone, Copy)]
struct Dims {
    t: usize,
    b: usize,
    h: usize,
}

/// A strided matrix in a slice: (elements, row stride, column stride).
type View<'a> = (&'a [f32], usize, usize);

/// The number of elements a `rows x cols` matrix with these strides spans.
fn extent(rows: usize, cols: usize, rs: usize, cs: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * rs + (cols - 1) * cs + 1
    }
}

/// `dst[m x n] = (accumulate ? dst : 0) + lhs[m x k] rhs[k x n]` on the calling thread, each
/// operand a strided view. Panics if a view is shorter than its strides address.
fn matmul((m, n, k): (usize, usize, usize), dst: (&mut [f32], usize, usize), accumulate: bool, lhs: View, rhs: View) {
    assert!(dst.0.len() >= extent(m, n, dst.1, dst.2), "matmul: dst too short");
    assert!(lhs.0.len() >= extent(m, k, lhs.1, lhs.2), "matmul: lhs too short");
    assert!(rhs.0.len() >= extent(k, n, rhs.1, rhs.2), "matmul: rhs too short");
    // SAFETY: the assertions above keep every address the strides reach inside its slice, and
    // `dst` is borrowed mutably, so it aliases neither input.
    #[allow(unsafe_code)]
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.0.as_mut_ptr(),
            dst.2 as isize,
            dst.1 as isize,
            accumulate,
            lhs.0.as_ptr(),
            lhs.2 as isize,
            lhs.1 as isize,
            rhs.0.as_ptr(),
            rhs.2 as isize,
            rhs.1 as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// The forward recurrence: the output `[(T + 1) * B, H]` and the activations.
#[inline(always)]
fn forward(projected: &[f32], w_hh: &[f32], state0: &[f32], keep: &[f32], d: Dims) -> (Vec<f32>, Activations) {
    let Dims { t, b, h } = d;
    let h4 = 4 * h;
    let mut act = Activations {
        gates: projected.to_vec(),
        h_in: vec![0.0; t * b * h],
        c_in: vec![0.0; t * b * h],
        tanh_c: vec![0.0; t * b * h],
    };
    let mut out = vec![0.0f32; (t + 1) * b * h];
    let mut c_state: Vec<f32> = state0
        .chunks_exact(2 * h)
        .flat_map(|r| r[h..].iter().copied())
        .collect();
    for step in 0..t {
        for r in 0..b {
            let row = step * b + r;
            let k = keep[row];
            let h_prev = if step == 0 {
                &state0[r * 2 * h..r * 2 * h + h]
            } else {
                &out[(row - b) * h..(row - b + 1) * h]
            };
            for (dst, &v) in act.h_in[row * h..(row + 1) * h].iter_mut().zip(h_prev) {
                *dst = k * v;
            }
            for (dst, &v) in act.c_in[row * h..(row + 1) * h]
                .iter_mut()
                .zip(&c_state[r * h..(r + 1) * h])
            {
                *dst = k * v;
            }
        }
        // gates[step] += h_in[step] W_hh^T (W_hh is 4H x H row-major, read transposed).
        matmul(
            (b, h4, h),
            (&mut act.gates[step * b * h4..], h4, 1),
            true,
            (&act.h_in[step * b * h..], h, 1),
            (w_hh, 1, h),
        );
        for r in 0..b {
            let row = step * b + r;
            let g = &mut act.gates[row * h4..(row + 1) * h4];
            let (c_in, tanh_c) = (
                &act.c_in[row * h..(row + 1) * h],
                &mut act.tanh_c[row * h..(row + 1) * h],
            );
            let (c_out, h_out) = (&mut c_state[r * h..(r + 1) * h], &mut out[row * h..(row + 1) * h]);
            cell_forward(g, c_in, c_out, tanh_c, h_out, h);
        }
    }
    out[t * b * h..].copy_from_slice(&c_state);
    (out, act)
}

/// One row of the cell: activates the gate pre-activations `g` `[4H]` in place and writes the
/// new cell state, its tanh and the new hidden state.
#[inline(always)]
fn cell_forward(g: &mut [f32], c_in: &[f32], c_out: &mut [f32], tanh_c: &mut [f32], h_out: &mut [f32], h: usize) {
    let (gi, rest) = g.split_at_mut(h);
    let (gf, rest) = rest.split_at_mut(h);
    let (gg, go) = rest.split_at_mut(h);
    let (gi, gf, gg, go) = (&mut gi[..h], &mut gf[..h], &mut gg[..h], &mut go[..h]);
    let (c_in, c_out, tanh_c, h_out) = (&c_in[..h], &mut c_out[..h], &mut tanh_c[..h], &mut h_out[..h]);
    // Fixed-length slices indexed in one loop: no bounds checks, so the loop vectorizes.
    for j in 0..h {
        gi[j] = sigmoid(gi[j]);
        gf[j] = sigmoid(gf[j]);
        gg[j] = tanh(gg[j]);
        go[j] = sigmoid(go[j]);
        let c = gf[j] * c_in[j] + gi[j] * gg[j];
        c_out[j] = c;
        let tc = tanh(c);
        tanh_c[j] = tc;
        h_out[j] = go[j] * tc;
    }
}

/// Gradients of one backward pass.
struct Grads {
    projected: Vec<f32>,
    w_hh: Vec<f32>,
    state0: Vec<f32>,
}

/// Backpropagation through time from the output gradient `grad` `[(T + 1) * B, H]`.
#[inline(always)]
fn backward(act: &Activations, w_hh: &[f32], keep: &[f32], grad: &[f32], d: Dims) -> Grads {
    let Dims { t, b, h } = d;
    let h4 = 4 * h;
    let mut d_gates = vec![0.0f32; t * b * h4];
    // Gradients with respect to the state leaving the current step (from the steps after it).
    let mut dh_next = vec![0.0f32; b * h];
    let mut dc_next = grad[t * b * h..].to_vec();
    for step in (0..t).rev() {
        for r in 0..b {
            let row = step * b + r;
            cell_backward(
                act,
                row,
                (&grad[row * h..(row + 1) * h], &dh_next[r * h..(r + 1) * h]),
                &mut dc_next[r * h..(r + 1) * h],
                &mut d_gates[row * h4..(row + 1) * h4],
                h,
            );
        }
        // dh_in = d_gates[step] W_hh
        matmul(
            (b, h, h4),
            (&mut dh_next, h, 1),
            false,
            (&d_gates[step * b * h4..], h4, 1),
            (w_hh, h, 1),
        );
        // The state entering the step was masked: so is its gradient.
        for r in 0..b {
            let k = keep[step * b + r];
            dh_next[r * h..(r + 1) * h].iter_mut().for_each(|v| *v *= k);
            dc_next[r * h..(r + 1) * h].iter_mut().for_each(|v| *v *= k);
        }
    }
    // dW_hh = sum over steps and rows of d_gates^T h_in: one product over all T * B rows
    // (d_gates read transposed).
    let mut d_w = vec![0.0f32; h4 * h];
    matmul(
        (h4, h, t * b),
        (&mut d_w, h, 1),
        false,
        (&d_gates, 1, h4),
        (&act.h_in, h, 1),
    );
    let state0 = dh_next
        .chunks_exact(h)
        .zip(dc_next.chunks_exact(h))
        .flat_map(|(dh, dc)| dh.iter().chain(dc).copied())
        .collect();
    Grads {
        projected: d_gates,
        w_hh: d_w,
        state0,
    }
}

/// One row of the cell's backward: from the gradient of its hidden output (`dh_out` from the
/// loss plus `dh_next` from the next step) and of its cell output (`dc`, replaced by the
/// gradient of the cell state entering the step), the gate pre-activation gradients.
#[inline(always)]
fn cell_backward(
    act: &Activations,
    row: usize,
    (dh_out, dh_next): (&[f32], &[f32]),
    dc: &mut [f32],
    d_gates: &mut [f32],
    h: usize,
) {
    let g = &act.gates[row * 4 * h..(row + 1) * 4 * h];
    let (gi, gf, gg, go) = (&g[..h], &g[h..2 * h], &g[2 * h..3 * h], &g[3 * h..4 * h]);
    let (c_in, tc) = (&act.c_in[row * h..(row + 1) * h], &act.tanh_c[row * h..(row + 1) * h]);
    let (di, rest) = d_gates.split_at_mut(h);
    let (df, rest) = rest.split_at_mut(h);
    let (dg, d_o) = rest.split_at_mut(h);
    let (di, df, dg, d_o) = (&mut di[..h], &mut df[..h], &mut dg[..h], &mut d_o[..h]);
    let (dh_out, dh_next, dc) = (&dh_out[..h], &dh_next[..h], &mut dc[..h]);
    for j in 0..h {
        let (i, f, gv, o, tcj) = (gi[j], gf[j], gg[j], go[j], tc[j]);
        let dh = dh_out[j] + dh_next[j];
        let dcj = dc[j] + dh * o * (1.0 - tcj * tcj);
        di[j] = dcj * gv * i * (1.0 - i);
        df[j] = dcj * c_in[j] * f * (1.0 - f);
        dg[j] = dcj * i * (1.0 - gv * gv);
        d_o[j] = dh * tcj * o * (1.0 - o);
        dc[j] = dcj * f;
    }
}

/// Runs `f` on the f32 elements of contiguous CPU tensors, borrowed in place (no copies).
fn with_slices<R>(tensors: &[&Tensor], f: impl FnOnce(&[&[f32]]) -> R) -> Result<R> {
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(tensors.len());
    for (storage, layout) in &guards {
        let candle_core::Storage::Cpu(cpu) = &**storage else {
            candle_core::bail!("lstm-sequence: only the CPU is supported");
        };
        slices.push(contiguous(cpu, layout, "lstm-sequence")?);
    }
    Ok(f(&slices))
}

impl LstmSequence {
    fn dims(&self, projected: &[usize], w_hh: &[usize], state0: &[usize]) -> Result<Dims> {
        let (&[t, b, h4], &[h4w, h], &[bs, h2]) = (projected, w_hh, state0) else {
            candle_core::bail!("lstm-sequence: shapes {projected:?}, {w_hh:?}, {state0:?}");
        };
        if t != self.steps || h4 != 4 * h || h4w != h4 || bs != b || h2 != 2 * h || t == 0 {
            candle_core::bail!("lstm-sequence: shapes {projected:?}, {w_hh:?}, {state0:?} do not match");
        }
        Ok(Dims { t, b, h })
    }
}

impl CustomOp3 for LstmSequence {
    fn name(&self) -> &'static str {
        "lstm-sequence"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = self.dims(l1.dims(), l2.dims(), l3.dims())?;
        let (p, w, s0) = (
            contiguous(s1, l1, self.name())?,
            contiguous(s2, l2, self.name())?,
            contiguous(s3, l3, self.name())?,
        );
        let (out, act) = with_wide_simd(
            #[inline(always)]
            || forward(p, w, s0, &self.keep, d),
        );
        *self.cache.lock().unwrap_or_else(|e| e.into_inner()) = Some(act);
        Ok((CpuStorage::F32(out), Shape::from(((d.t + 1) * d.b, d.h))))
    }

    fn bwd(
        &self,
        projected: &Tensor,
        w_hh: &Tensor,
        state0: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.dims(projected.dims(), w_hh.dims(), state0.dims())?;
        let cached = self.cache.lock().unwrap_or_else(|e| e.into_inner()).take();
        let inputs = [w_hh, grad, projected, state0].map(|t| t.contiguous());
        let [w_hh_c, grad, projected_c, state0_c] = inputs;
        let g = with_slices(&[&w_hh_c?, &grad?, &projected_c?, &state0_c?], |s| {
            let (w, grad) = (s[0], s[1]);
            let act = match cached {
                Some(act) => act,
                None => {
                    with_wide_simd(
                        #[inline(always)]
                        || forward(s[2], w, s[3], &self.keep, d),
                    )
                    .1
                }
            };
            with_wide_simd(
                #[inline(always)]
                || backward(&act, w, &self.keep, grad, d),
            )
        })?;
        let dev = projected.device();
        Ok((
            Some(Tensor::from_vec(g.projected, projected.shape(), dev)?),
            Some(Tensor::from_vec(g.w_hh, w_hh.shape(), dev)?),
            Some(Tensor::from_vec(g.state0, state0.shape(), dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, DType, Device, Var};

    /// The textbook LSTM stepped with candle's own ops.
    fn reference(lstm: &Lstm, x: &Tensor, h0: &Tensor, c0: &Tensor, keep: &[f32]) -> Result<(Tensor, Tensor)> {
        let (t_len, b, _) = x.dims3()?;
        let (mut h, mut c) = (h0.clone(), c0.clone());
        let mut hs = Vec::new();
        for t in 0..t_len {
            let k = Tensor::new(&keep[t * b..(t + 1) * b], x.device())?.unsqueeze(1)?;
            let (h_in, c_in) = (h.broadcast_mul(&k)?, c.broadcast_mul(&k)?);
            let pre = (x
                .get(t)?
                .matmul(&lstm.w_ih.t()?)?
                .broadcast_add(&lstm.b_ih)?
                .broadcast_add(&lstm.b_hh)?
                + h_in.matmul(&lstm.w_hh.t()?)?)?;
            let gates = pre.chunk(4, D::Minus1)?;
            let sig = |x: &Tensor| candle_nn::ops::sigmoid(x);
            c = ((sig(&gates[1])? * c_in)? + (sig(&gates[0])? * gates[2].tanh()?)?)?;
            h = (sig(&gates[3])? * c.tanh()?)?;
            hs.push(h.clone());
        }
        Ok((Tensor::cat(&hs, 0)?, c))
    }

    #[test]
    fn the_sequence_op_matches_the_textbook_lstm_with_episode_starts_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        let (t_len, b, n_in, h) = (5, 3, 4, 6);
        let varmap = candle_nn::VarMap::new();
        let lstm = Lstm::new(n_in, h, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
        for (k, var) in varmap.all_vars().iter().enumerate() {
            let n = var.elem_count();
            let v: Vec<f32> = (0..n).map(|i| ((i * 7 + k * 13) as f32 * 0.37).sin() * 0.5).collect();
            var.set(&Tensor::from_vec(v, var.shape(), &dev)?)?;
        }
        let wave = |n: usize, f: f32| -> Vec<f32> { (0..n).map(|i| (i as f32 * f).cos()).collect() };
        let x = Var::from_tensor(&Tensor::from_vec(wave(t_len * b * n_in, 0.7), (t_len, b, n_in), &dev)?)?;
        let h0 = Var::from_tensor(&Tensor::from_vec(wave(b * h, 1.3), (b, h), &dev)?)?;
        let c0 = Var::from_tensor(&Tensor::from_vec(wave(b * h, 0.9), (b, h), &dev)?)?;
        // Sequence 1 starts a new episode at step 2, sequence 2 at step 0.
        let mut keep = vec![1.0f32; t_len * b];
        keep[2 * b + 1] = 0.0;
        keep[2] = 0.0;
        let out = lstm.sequence(x.as_tensor(), h0.as_tensor(), c0.as_tensor(), keep.clone())?;
        let (hs_ref, c_ref) = reference(&lstm, x.as_tensor(), h0.as_tensor(), c0.as_tensor(), &keep)?;
        let max_diff = |a: &Tensor, r: &Tensor| -> Result<f32> { (a - r)?.abs()?.max_all()?.to_scalar::<f32>() };
        assert!(max_diff(&out.hidden, &hs_ref)? < 1e-6);
        assert!(max_diff(&out.c, &c_ref)? < 1e-6);
        assert!(max_diff(&out.h, &hs_ref.narrow(0, (t_len - 1) * b, b)?)? < 1e-6);
        // A loss on every hidden state and on the final cell state.
        let weights = Tensor::from_vec(wave(t_len * b * h, 0.45), (t_len * b, h), &dev)?;
        let loss = |hs: &Tensor, c: &Tensor| -> Result<Tensor> { (hs * &weights)?.sum_all()? + c.sqr()?.sum_all()? };
        let (g, g_ref) = (
            loss(&out.hidden, &out.c)?.backward()?,
            loss(&hs_ref, &c_ref)?.backward()?,
        );
        let mut checked = 0;
        for var in varmap.all_vars().iter().chain([&x, &h0, &c0]) {
            let (a, r) = (
                g.get(var).expect("sequence grad"),
                g_ref.get(var).expect("reference grad"),
            );
            let diff = max_diff(a, r)?;
            assert!(
                diff < 1e-5,
                "gradient of a {:?} variable differs by {diff}",
                var.shape()
            );
            checked += 1;
        }
        assert_eq!(checked, 7);
        // The sequence-2 state was reset at step 0: h0 and c0 of it get no gradient.
        let dh0 = g
            .get(&h0)
            .expect("h0 grad")
            .get(2)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert_eq!(dh0, 0.0);
        Ok(())
    }
}
