//! Fused element-wise activations with their own backward passes: ELU and (tanh-approximated)
//! GELU.
//!
//! Why: candle's `elu` runs a scalar `expf` per element and its backward builds about ten
//! full-size temporaries (masks, casts, products); `gelu`'s backward is similar. On a PPO
//! minibatch of 3072 samples these dominated the MLP update. Here each forward and each
//! backward is one pass over contiguous memory, with a branch-free `exp` that the compiler
//! vectorizes. The results are deterministic (no threads, fixed evaluation order).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

const LOG2_E: f32 = std::f32::consts::LOG2_E;
/// ln 2 split in a high part exact in f32 and a low correction (Cody-Waite reduction).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// 1.5 * 2^23: adding it rounds an f32 of magnitude < 2^22 to the nearest integer.
const ROUND_MAGIC: f32 = 12_582_912.0;

/// e^x to about 1 ulp for x in [-87, 88] (clamped outside), without branches so that a loop of
/// it vectorizes: x = n ln 2 + r, |r| <= ln2 / 2, e^r by Cephes' degree-6 polynomial, 2^n from
/// the exponent bits.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2_E + ROUND_MAGIC;
    let n = shifted - ROUND_MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let er = p * r * r + r + 1.0;
    // The low mantissa bits of `shifted` hold n (two's complement); 127 + n is the exponent.
    let n_bits = shifted.to_bits().wrapping_sub(ROUND_MAGIC.to_bits());
    er * f32::from_bits(n_bits.wrapping_add(127) << 23)
}

/// Runs `f` compiled for the widest vector instructions the CPU has (AVX-512, else AVX2 + FMA,
/// else the build's baseline), chosen at run time. Why: the build targets baseline x86-64, so
/// the element-wise loops here would otherwise use 4-wide SSE; inlined into these wrappers the
/// same code runs 8 or 16 lanes wide. Results do not depend on the choice: the loops are
/// element-wise or keep their summation order, and nothing is contracted into FMAs.
#[inline(always)]
pub(crate) fn with_wide_simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
        fn avx512<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        let has_avx2 = std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
        if has_avx2 && std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512vl")
        {
            // SAFETY: the CPU has the features `avx512` is compiled for.
            #[allow(unsafe_code)]
            return unsafe { avx512(f) };
        }
        if has_avx2 {
            // SAFETY: the CPU has the features `avx2` is compiled for.
            #[allow(unsafe_code)]
            return unsafe { avx2(f) };
        }
    }
    f()
}

/// Sets this thread's SSE/AVX control register to flush subnormal results to zero and to read
/// subnormal inputs as zero (FTZ and DAZ; what `torch.set_flush_denormal(True)` does). Threads
/// started afterwards inherit it. Why: as a policy trains, attention probabilities and products
/// of small gradients fall into the subnormal range, where every x86 multiply or add that meets
/// one takes a slow microcode path; a DynaMITE run's update went from 11 s to 50 s per iteration
/// between its 60th and 90th iteration that way. Values below 1.2e-38 carry no information for
/// these models. Returns whether the register was set (false on other architectures).
pub fn flush_subnormals_to_zero() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        const FTZ: u32 = 1 << 15;
        const DAZ: u32 = 1 << 6;
        // SAFETY: reading and writing MXCSR only changes how this thread rounds subnormals.
        #[allow(unsafe_code, deprecated)]
        unsafe {
            use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
            _mm_setcsr(_mm_getcsr() | FTZ | DAZ);
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The f32 elements of a contiguous CPU storage (an error naming `op` otherwise).
pub(crate) fn contiguous<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: only f32 is supported");
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("{op}: the input must be contiguous");
    };
    Ok(&data[start..end])
}

#[inline(always)]
fn map1(storage: &CpuStorage, layout: &Layout, op: &str, f: impl Fn(f32) -> f32) -> Result<(CpuStorage, Shape)> {
    let x = contiguous(storage, layout, op)?;
    Ok((
        CpuStorage::F32(x.iter().map(|&v| f(v)).collect()),
        layout.shape().clone(),
    ))
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn map2(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    op: &str,
    f: impl Fn(f32, f32) -> f32,
) -> Result<(CpuStorage, Shape)> {
    let (a, b) = (contiguous(s1, l1, op)?, contiguous(s2, l2, op)?);
    if l1.shape() != l2.shape() {
        candle_core::bail!("{op}: shapes {:?} and {:?} differ", l1.shape(), l2.shape());
    }
    let out = a.iter().zip(b).map(|(&x, &y)| f(x, y)).collect();
    Ok((CpuStorage::F32(out), l1.shape().clone()))
}

/// ELU with alpha 1: x for x > 0, e^x - 1 otherwise.
struct Elu;

/// The ELU backward from the forward's output y: dy/dx = 1 for y > 0, y + 1 otherwise.
struct EluGrad;

impl CustomOp1 for Elu {
    fn name(&self) -> &'static str {
        "fused-elu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        with_wide_simd(
            #[inline(always)]
            || map1(storage, layout, self.name(), |x| if x > 0.0 { x } else { exp(x) - 1.0 }),
        )
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(&grad_res.contiguous()?, &EluGrad)?))
    }
}

impl CustomOp2 for EluGrad {
    fn name(&self) -> &'static str {
        "fused-elu-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        with_wide_simd(
            #[inline(always)]
            || {
                map2(
                    s1,
                    l1,
                    s2,
                    l2,
                    self.name(),
                    |y, g| if y > 0.0 { g } else { g * (y + 1.0) },
                )
            },
        )
    }
}

/// sqrt(2 / pi).
const GELU_K: f32 = 0.797_884_6;
const GELU_C: f32 = 0.044_715;

/// tanh(u) = 1 - 2 / (e^{2u} + 1), exact at both tails thanks to the clamp inside `exp`.
#[inline(always)]
pub(crate) fn tanh(u: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * u) + 1.0)
}

/// GELU, tanh approximation: 0.5 x (1 + tanh(k (x + c x^3))) (candle's `gelu`).
struct Gelu;

/// The GELU backward from the forward's input x.
struct GeluGrad;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "fused-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        with_wide_simd(
            #[inline(always)]
            || {
                map1(storage, layout, self.name(), |x| {
                    0.5 * x * (1.0 + tanh(GELU_K * (x + GELU_C * x * x * x)))
                })
            },
        )
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(&grad_res.contiguous()?, &GeluGrad)?))
    }
}

impl CustomOp2 for GeluGrad {
    fn name(&self) -> &'static str {
        "fused-gelu-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        with_wide_simd(
            #[inline(always)]
            || {
                map2(s1, l1, s2, l2, self.name(), |x, g| {
                    let t = tanh(GELU_K * (x + GELU_C * x * x * x));
                    let dt = (1.0 - t * t) * GELU_K * (1.0 + 3.0 * GELU_C * x * x);
                    g * (0.5 * (1.0 + t) + 0.5 * x * dt)
                })
            },
        )
    }
}

/// `y + b` for `y` `[N, D]` and a bias `b` `[D]`; the bias gradient is the column sum of the
/// output gradient, accumulated row by row (candle's broadcast-add backward reduces over the
/// batch dimension with a strided kernel).
struct AddBias;

/// Column sums of `[N, D]`: `[D]`.
struct ColumnSum;

fn rows(layout: &Layout, op: &str) -> Result<(usize, usize)> {
    match layout.dims() {
        [n, d] => Ok((*n, *d)),
        dims => candle_core::bail!("{op}: expected a matrix, got {dims:?}"),
    }
}

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "fused-add-bias"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        with_wide_simd(
            #[inline(always)]
            || {
                let (y, b) = (contiguous(s1, l1, self.name())?, contiguous(s2, l2, self.name())?);
                let (_, d) = rows(l1, self.name())?;
                if b.len() != d {
                    candle_core::bail!("{}: bias of {} for rows of {d}", self.name(), b.len());
                }
                let mut out = y.to_vec();
                for row in out.chunks_exact_mut(d) {
                    row.iter_mut().zip(b).for_each(|(o, &b)| *o += b);
                }
                Ok((CpuStorage::F32(out), l1.shape().clone()))
            },
        )
    }

    fn bwd(&self, _y: &Tensor, _b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let bias_grad = grad.apply_op1_no_bwd(&ColumnSum)?;
        Ok((Some(grad), Some(bias_grad)))
    }
}

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "column-sum"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        with_wide_simd(
            #[inline(always)]
            || {
                let x = contiguous(storage, layout, self.name())?;
                let (_, d) = rows(layout, self.name())?;
                let mut sum = vec![0.0f32; d];
                for row in x.chunks_exact(d) {
                    sum.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
                }
                Ok((CpuStorage::F32(sum), Shape::from(d)))
            },
        )
    }
}

/// `x W^T + b` over the last dimension of `x` (any rank), as one matrix product on the flattened
/// leading dimensions. Why: candle-nn's `Linear` broadcasts W over the batch of a rank-3 input,
/// which runs one tiny product per sequence and reduces a `[B, out, in]` gradient.
pub fn linear(layer: &candle_nn::Linear, x: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let (&in_dim, lead) = dims
        .split_last()
        .ok_or_else(|| candle_core::Error::Msg("linear of a scalar".into()))?;
    let flat = x.reshape((lead.iter().product::<usize>(), in_dim))?;
    let mut y = flat.matmul(&layer.weight().t()?)?;
    if let Some(b) = layer.bias() {
        y = y.apply_op2(b, AddBias)?;
    }
    let out_dim = y.dim(1)?;
    y.reshape([lead, &[out_dim]].concat())
}

/// The logistic function, vectorizable (see `exp`).
#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// Softmax over the last dimension of a matrix `[N, D]`; backward from the output:
/// dx = y (dy - sum(dy y)).
struct Softmax;

/// The softmax backward from (y, dy).
struct SoftmaxGrad;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "fused-softmax"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        with_wide_simd(
            #[inline(always)]
            || {
                let x = contiguous(storage, layout, self.name())?;
                let (_, d) = rows(layout, self.name())?;
                let mut out = vec![0.0f32; x.len()];
                for (row, o) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
                    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let mut sum = 0.0f32;
                    for (o, &v) in o.iter_mut().zip(row) {
                        *o = exp(v - max);
                        sum += *o;
                    }
                    let inv = 1.0 / sum;
                    o.iter_mut().for_each(|v| *v *= inv);
                }
                Ok((CpuStorage::F32(out), layout.shape().clone()))
            },
        )
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(&grad_res.contiguous()?, &SoftmaxGrad)?))
    }
}

impl CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "fused-softmax-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        with_wide_simd(
            #[inline(always)]
            || {
                let (y, dy) = (contiguous(s1, l1, self.name())?, contiguous(s2, l2, self.name())?);
                let (_, d) = rows(l1, self.name())?;
                let mut out = vec![0.0f32; y.len()];
                for ((y, dy), o) in y.chunks_exact(d).zip(dy.chunks_exact(d)).zip(out.chunks_exact_mut(d)) {
                    let dot: f32 = y.iter().zip(dy).map(|(a, b)| a * b).sum();
                    for ((o, &y), &g) in o.iter_mut().zip(y).zip(dy) {
                        *o = y * (g - dot);
                    }
                }
                Ok((CpuStorage::F32(out), l1.shape().clone()))
            },
        )
    }
}

/// Layer norm over the last dimension of `[N, D]` with gain and bias `[D]`.
struct LayerNorm {
    eps: f32,
}

/// The layer-norm backward from (x, gain, dy): `[N + 2, D]`, the rows of dx, then d gain, then
/// d bias.
struct LayerNormGrad {
    eps: f32,
}

/// Mean and 1 / sqrt(var + eps) of a row.
#[inline(always)]
fn row_moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// Rows and width of a layer norm's input `l1`, checking that `l2` is `[D]` and `l3` is `l3_dims`
/// (a `[D]` bias forward, a `[N, D]` output gradient backward).
fn layer_norm_dims(l1: &Layout, l2: &Layout, l3: &Layout, l3_is_matrix: bool, op: &str) -> Result<(usize, usize)> {
    let (n, d) = rows(l1, op)?;
    let l3_ok = if l3_is_matrix {
        l3.dims() == [n, d]
    } else {
        l3.dims() == [d]
    };
    if l2.dims() != [d] || !l3_ok {
        candle_core::bail!("{op}: shapes {:?} {:?} {:?}", l1.dims(), l2.dims(), l3.dims());
    }
    Ok((n, d))
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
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
        with_wide_simd(
            #[inline(always)]
            || {
                let x = contiguous(s1, l1, self.name())?;
                let (g, b) = (contiguous(s2, l2, self.name())?, contiguous(s3, l3, self.name())?);
                let (_, d) = layer_norm_dims(l1, l2, l3, false, self.name())?;
                let mut out = vec![0.0f32; x.len()];
                for (row, o) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
                    let (mean, inv_std) = row_moments(row, self.eps);
                    for (((o, &v), &g), &b) in o.iter_mut().zip(row).zip(g).zip(b) {
                        *o = (v - mean) * inv_std * g + b;
                    }
                }
                Ok((CpuStorage::F32(out), l1.shape().clone()))
            },
        )
    }

    fn bwd(
        &self,
        x: &Tensor,
        gain: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let n = x.dim(0)?;
        let all = x.apply_op3_no_bwd(gain, &grad.contiguous()?, &LayerNormGrad { eps: self.eps })?;
        Ok((Some(all.narrow(0, 0, n)?), Some(all.get(n)?), Some(all.get(n + 1)?)))
    }
}

impl CustomOp3 for LayerNormGrad {
    fn name(&self) -> &'static str {
        "fused-layer-norm-grad"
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
        with_wide_simd(
            #[inline(always)]
            || {
                let x = contiguous(s1, l1, self.name())?;
                let (g, dy) = (contiguous(s2, l2, self.name())?, contiguous(s3, l3, self.name())?);
                let (n, d) = layer_norm_dims(l1, l2, l3, true, self.name())?;
                let mut out = vec![0.0f32; (n + 2) * d];
                let (dx, params) = out.split_at_mut(n * d);
                let (dg, db) = params.split_at_mut(d);
                let mut xhat = vec![0.0f32; d];
                for ((row, dy), dx) in x.chunks_exact(d).zip(dy.chunks_exact(d)).zip(dx.chunks_exact_mut(d)) {
                    let (mean, inv_std) = row_moments(row, self.eps);
                    xhat.iter_mut().zip(row).for_each(|(h, &v)| *h = (v - mean) * inv_std);
                    // dxhat = dy * g; dx = inv_std (dxhat - mean(dxhat) - xhat mean(dxhat xhat))
                    let (mut s1, mut s2) = (0.0f32, 0.0f32);
                    for ((&h, &dy), &g) in xhat.iter().zip(dy).zip(g) {
                        s1 += dy * g;
                        s2 += dy * g * h;
                    }
                    let (m1, m2) = (s1 / d as f32, s2 / d as f32);
                    for (((dx, &h), &dy), &g) in dx.iter_mut().zip(&xhat).zip(dy).zip(g) {
                        *dx = inv_std * (dy * g - m1 - h * m2);
                    }
                    for (((dg, db), &h), &dy) in dg.iter_mut().zip(db.iter_mut()).zip(&xhat).zip(dy) {
                        *dg += dy * h;
                        *db += dy;
                    }
                }
                Ok((CpuStorage::F32(out), Shape::from((n + 2, d))))
            },
        )
    }
}

/// Softmax over the last dimension (any rank), differentiable.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let d = *dims
        .last()
        .ok_or_else(|| candle_core::Error::Msg("softmax of a scalar".into()))?;
    x.contiguous()?.reshape(((), d))?.apply_op1(Softmax)?.reshape(dims)
}

/// Layer norm over the last dimension (any rank) with `gain` and `bias` `[D]`, differentiable in
/// all three.
pub fn layer_norm(x: &Tensor, gain: &Tensor, bias: &Tensor, eps: f32) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let d = *dims
        .last()
        .ok_or_else(|| candle_core::Error::Msg("layer norm of a scalar".into()))?;
    x.contiguous()?
        .reshape(((), d))?
        .apply_op3(gain, bias, LayerNorm { eps })?
        .reshape(dims)
}

/// ELU (alpha 1), differentiable.
pub fn elu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Elu)
}

/// GELU (tanh approximation), differentiable.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Gelu)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn subnormals_are_flushed_to_zero_here_and_in_threads_started_afterwards() {
        fn run() -> f32 {
            std::hint::black_box(1e-30f32) * std::hint::black_box(1e-10f32)
        }
        assert!(run() > 0.0, "the product is a subnormal before");
        std::thread::spawn(|| {
            if flush_subnormals_to_zero() {
                assert_eq!(run(), 0.0, "flushed on this thread");
                let child = std::thread::spawn(run).join().expect("child");
                assert_eq!(child, 0.0, "inherited by a thread started afterwards");
                // Subnormal inputs read as zero too.
                let sub = std::hint::black_box(f32::from_bits(1));
                assert_eq!(std::hint::black_box(sub) * 2.0, 0.0);
            }
        })
        .join()
        .expect("thread");
    }

    #[test]
    fn exp_is_within_two_ulp_of_std_over_the_range() {
        let mut x = -87.0f32;
        while x < 88.0 {
            let (got, want) = (exp(x), x.exp());
            assert!(((got - want) / want).abs() < 2.5e-7, "exp({x}) = {got}, std {want}");
            x += 0.0137;
        }
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1000.0) < 1e-37 && exp(1000.0).is_finite());
    }

    fn values() -> Vec<f32> {
        (0..200).map(|i| (i as f32 - 100.0) * 0.061).collect()
    }

    /// Fused forward and backward equal candle's own ops to float rounding.
    fn check(fused: fn(&Tensor) -> Result<Tensor>, reference: fn(&Tensor) -> Result<Tensor>) -> Result<()> {
        let x = Var::new(values(), &Device::Cpu)?;
        let weights = Tensor::new(values(), &Device::Cpu)?.cos()?;
        let (y1, y2) = (fused(x.as_tensor())?, reference(x.as_tensor())?);
        let diff = (&y1 - &y2)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-6, "forward differs by {diff}");
        let g1 = y1.mul(&weights)?.sum_all()?.backward()?;
        let g2 = y2.mul(&weights)?.sum_all()?.backward()?;
        let (g1, g2) = (g1.get(&x).expect("fused grad"), g2.get(&x).expect("reference grad"));
        let diff = (g1 - g2)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "backward differs by {diff}");
        Ok(())
    }

    #[test]
    fn fused_elu_matches_candle() -> Result<()> {
        check(elu, |x| x.elu(1.0))
    }

    #[test]
    fn fused_gelu_matches_candle() -> Result<()> {
        check(gelu, |x| x.gelu())
    }

    #[test]
    fn fused_linear_matches_candle_nn_for_rank_2_and_3_inputs() -> Result<()> {
        use candle_nn::Module;
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(values(), &dev)?.reshape((8, 25))?.cos()?)?;
        let b = Var::from_tensor(&Tensor::new(&values()[..8], &dev)?)?;
        let layer = candle_nn::Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
        for shape in [vec![6, 25], vec![3, 2, 25]] {
            let n: usize = shape.iter().product();
            let x = Tensor::new((0..n).map(|i| (i as f32 * 0.37).sin()).collect::<Vec<_>>(), &dev)?.reshape(shape)?;
            let (y1, y2) = (linear(&layer, &x)?, layer.forward(&x)?);
            assert_eq!(y1.dims(), y2.dims());
            let diff = (&y1 - &y2)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(diff < 1e-5, "forward differs by {diff}");
            let g1 = y1.sqr()?.sum_all()?.backward()?;
            let g2 = y2.sqr()?.sum_all()?.backward()?;
            for var in [&w, &b] {
                let (a, c) = (g1.get(var).expect("fused grad"), g2.get(var).expect("reference grad"));
                let diff = (a - c)?.abs()?.max_all()?.to_scalar::<f32>()?;
                assert!(diff < 1e-3, "gradient differs by {diff}");
            }
        }
        Ok(())
    }

    #[test]
    fn fused_softmax_and_layer_norm_match_their_compositions() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::new(values(), &dev)?.reshape((2, 5, 20))?.sin()?)?;
        let gain = Var::from_tensor(&Tensor::new(&values()[..20], &dev)?.cos()?)?;
        let bias = Var::from_tensor(&Tensor::new(&values()[20..40], &dev)?.sin()?)?;
        let w = Tensor::new(values(), &dev)?.reshape((2, 5, 20))?.cos()?;
        let reference_ln = |x: &Tensor| -> Result<Tensor> {
            let mean = x.mean_keepdim(candle_core::D::Minus1)?;
            let c = x.broadcast_sub(&mean)?;
            let var = c.sqr()?.mean_keepdim(candle_core::D::Minus1)?;
            c.broadcast_div(&(var + 1e-5)?.sqrt()?)?
                .broadcast_mul(gain.as_tensor())?
                .broadcast_add(bias.as_tensor())
        };
        let pairs = [
            (
                softmax_last_dim(x.as_tensor())?,
                candle_nn::ops::softmax(x.as_tensor(), candle_core::D::Minus1)?,
            ),
            (
                layer_norm(x.as_tensor(), gain.as_tensor(), bias.as_tensor(), 1e-5)?,
                reference_ln(x.as_tensor())?,
            ),
        ];
        for (fused, reference) in pairs {
            assert!((&fused - &reference)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-5);
            let g1 = fused.mul(&w)?.sum_all()?.backward()?;
            let g2 = reference.mul(&w)?.sum_all()?.backward()?;
            for var in [&x, &gain, &bias] {
                match (g1.get(var), g2.get(var)) {
                    (Some(a), Some(b)) => {
                        let diff = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
                        assert!(diff < 1e-4, "gradient differs by {diff}");
                    }
                    (None, None) => {}
                    _ => panic!("a gradient is missing on one side"),
                }
            }
        }
        Ok(())
    }
}
