//! Why the image network's convolutions are slow on the Flex CPU backend (issue #6), and which
//! formulation of a 3×3, padding-1 convolution block (conv → ReLU → norm) is fastest there.
//!
//! Run with `cargo bench --bench conv` (`-- WORD` runs only the groups whose name contains
//! WORD). Groups, all on the default CNN (`NetConfig` defaults: 8 convolutions, widths 8…32,
//! strides 2,2,2,1,2,1,1,1, BatchNorm) at 64 px, batch 32:
//! - `layers`: per block, flex `Conv2d` (NCHW) forward on the inference device, forward on the
//!   autodiff device, its backward, the Adam step of the block's parameters, and the block's
//!   BatchNorm alone;
//! - `forms`: per block, forward (inference) and forward + backward (autodiff) of four
//!   formulations on the same weights: flex `Conv2d` in NCHW, im2col from `pad` + `unfold` in
//!   NCHW, im2col from `pad` + nine strided slices + `cat` in NHWC, and im2col by one row
//!   `select` on the NHWC matrix `[B·H·W, C]` (the formulation `nets.rs` uses); with the cost
//!   of the same GEMM alone as the floor;
//! - `stack`: the whole CNN (first layer on im2col patches in both, as `nets.rs`), flex NCHW vs
//!   NHWC select: inference forward, training forward + backward, + Adam; BatchNorm and
//!   GroupNorm;
//! - `threads`: CPU time over wall time of the training step (are both cores busy?) and the
//!   step under rayon pools of 1 and 2 threads;
//! - `state`: pieces of a state-network update (batch 64, hidden 100-50).
//!
//! Other builds may run on the same machine: every comparison runs its variants interleaved,
//! round by round, in one process, and reports the median over the rounds.

use std::hint::black_box;
use std::time::{Duration, Instant};

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, GroupNorm, GroupNormConfig, PaddingConfig2d};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::activation::relu;
use burn::tensor::ops::PadMode;
use burn::tensor::{Device, Int, Slice, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use hbl::rl::backend;

/// One timed variant: a name and the closure that runs it once.
struct Variant<'a> {
    name: String,
    run: Box<dyn FnMut() + 'a>,
}

fn variant<'a>(name: impl Into<String>, run: impl FnMut() + 'a) -> Variant<'a> {
    Variant {
        name: name.into(),
        run: Box::new(run),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Runs the variants round by round (each for `slice` per round, at least once) and returns the
/// median ms per call of each.
fn interleaved(rounds: usize, slice: Duration, variants: &mut [Variant]) -> Vec<f64> {
    for v in variants.iter_mut() {
        (v.run)();
    }
    let mut samples = vec![Vec::new(); variants.len()];
    for _ in 0..rounds {
        for (i, v) in variants.iter_mut().enumerate() {
            let start = Instant::now();
            let mut n = 0u32;
            while n == 0 || start.elapsed() < slice {
                (v.run)();
                n += 1;
            }
            samples[i].push(start.elapsed().as_secs_f64() * 1e3 / f64::from(n));
        }
    }
    samples.into_iter().map(median).collect()
}

fn print_table(title: &str, variants: &[Variant], ms: &[f64]) {
    println!("{title}");
    for (v, t) in variants.iter().zip(ms) {
        println!("  {:<58} {t:>9.3} ms", v.name);
    }
}

/// Process CPU time (user + system, all threads) in seconds, from `/proc/self/stat` (clock
/// ticks of 1/100 s).
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the command name, which is in parentheses and may hold spaces.
    let rest = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| {
        f.get(i)
            .and_then(|s| s.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name.
    (tick(11) + tick(12)) / 100.0
}

/// One conv block of the CNN: 3×3 convolution, padding 1 → ReLU → BatchNorm.
#[derive(Module, Debug)]
struct Block {
    conv: Conv2d,
    bn: BatchNorm,
    gn: GroupNorm,
    #[module(skip)]
    stride: usize,
}

/// The CNN's conv blocks.
#[derive(Module, Debug)]
struct Cnn {
    blocks: Vec<Block>,
}

fn random(rng: &mut ChaCha8Rng, n: usize, k: f64) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-k..k) as f32).collect()
}

fn block(rng: &mut ChaCha8Rng, c_in: usize, c_out: usize, stride: usize, device: &Device) -> Block {
    let mut conv = Conv2dConfig::new([c_in, c_out], [3, 3])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(device);
    let k = 1.0 / ((c_in * 9) as f64).sqrt();
    conv.weight = Param::from_tensor(Tensor::from_data(
        TensorData::new(random(rng, c_out * c_in * 9, k), [c_out, c_in, 3, 3]),
        device,
    ));
    conv.bias = Some(Param::from_tensor(Tensor::from_data(
        TensorData::new(random(rng, c_out, k), [c_out]),
        device,
    )));
    Block {
        conv,
        bn: BatchNormConfig::new(c_out).init(device),
        gn: GroupNormConfig::new(1, c_out).init(device),
        stride,
    }
}

/// (c_in, c_out, stride, input side) of each block of the default CNN at `px`.
fn layout(px: usize) -> Vec<(usize, usize, usize, usize)> {
    let config = hbl::rl::NetConfig::new();
    let widths = hbl::rl::nets::cnn_widths(&config);
    let mut c_in = 3;
    let mut side = px;
    let mut out = Vec::new();
    for (&c_out, &s) in widths.iter().zip(&config.cnn_strides) {
        out.push((c_in, c_out, s, side));
        c_in = c_out;
        side = (side - 1) / s + 1;
    }
    out
}

fn out_side(side: usize, stride: usize) -> usize {
    (side - 1) / stride + 1
}

#[derive(Clone, Copy, PartialEq)]
enum Norm {
    /// BatchNorm: burn's module on NCHW; column statistics from primitives on NHWC rows.
    Batch,
    /// burn's BatchNorm module whatever the layout.
    BatchModule,
    Group,
    None,
}

// ---------------------------------------------------------------------------------------------
// The formulations. All compute the same block on the same parameters.
// ---------------------------------------------------------------------------------------------

/// flex `Conv2d` on NCHW.
fn flex_nchw(b: &Block, x: Tensor<4>, norm: Norm) -> Tensor<4> {
    let y = relu(b.conv.forward(x));
    match norm {
        Norm::Batch | Norm::BatchModule => b.bn.forward(y),
        Norm::Group => b.gn.forward(y),
        Norm::None => y,
    }
}

/// im2col from `pad` + two `unfold`s on NCHW, one GEMM, back to NCHW.
fn unfold_nchw(b: &Block, x: Tensor<4>) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let s = b.stride;
    let (ho, wo) = (out_side(h, s), out_side(w, s));
    let [c_out, ..] = b.conv.weight.dims();
    let xp = x.pad([(1, 1), (1, 1)], PadMode::Constant(0.0));
    // [n, c, ho, wp, 3] → [n, c, ho, wo, 3, 3]
    let cols: Tensor<6> = xp.unfold::<5, _>(2, 3, s).unfold(3, 3, s);
    let cols = cols
        .permute([0, 2, 3, 1, 4, 5])
        .reshape([n * ho * wo, c * 9]);
    let wt = b.conv.weight.val().reshape([c_out, c * 9]).transpose();
    let mut y = cols.matmul(wt);
    if let Some(bias) = &b.conv.bias {
        y = y.add(bias.val().unsqueeze_dim::<2>(0));
    }
    let y = relu(y).reshape([n, ho, wo, c_out]).permute([0, 3, 1, 2]);
    b.bn.forward(y)
}

/// The weight as the `[9·c_in, c_out]` matrix of an NHWC im2col, rows in (ky, kx, c) order.
fn nhwc_weight(conv: &Conv2d) -> Tensor<2> {
    let [c_out, c_in, kh, kw] = conv.weight.dims();
    conv.weight
        .val()
        .permute([2, 3, 1, 0])
        .reshape([kh * kw * c_in, c_out])
}

fn bias_relu(conv: &Conv2d, y: Tensor<2>) -> Tensor<2> {
    let y = match &conv.bias {
        Some(bias) => y.add(bias.val().unsqueeze_dim::<2>(0)),
        None => y,
    };
    relu(y)
}

/// im2col from `pad` + nine strided slices + `cat` on NHWC `[n, h, w, c]`; returns NHWC.
fn slices_nhwc(b: &Block, x: Tensor<4>) -> Tensor<4> {
    let [n, h, w, c] = x.dims();
    let s = b.stride;
    let (ho, wo) = (out_side(h, s), out_side(w, s));
    let [c_out, ..] = b.conv.weight.dims();
    let xp = x.pad([(1, 1), (1, 1), (0, 0)], PadMode::Constant(0.0));
    let mut taps = Vec::with_capacity(9);
    for ky in 0..3 {
        for kx in 0..3 {
            taps.push(xp.clone().slice([
                Slice::new(0, None, 1),
                Slice::new(
                    ky as isize,
                    Some((ky + s * (ho - 1) + 1) as isize),
                    s as isize,
                ),
                Slice::new(
                    kx as isize,
                    Some((kx + s * (wo - 1) + 1) as isize),
                    s as isize,
                ),
                Slice::new(0, None, 1),
            ]));
        }
    }
    let cols = Tensor::cat(taps, 3).reshape([n * ho * wo, 9 * c]);
    let y = bias_relu(&b.conv, cols.matmul(nhwc_weight(&b.conv)));
    b.bn.forward(y).reshape([n, ho, wo, c_out])
}

/// Row indices of the NHWC im2col of an `[n·h·w, c]` matrix with one zero row appended at
/// index `n·h·w` (the padding): `[n·ho·wo·9]`, in (image, oy, ox, ky, kx) order.
fn im2col_rows(n: usize, h: usize, w: usize, s: usize) -> Vec<i64> {
    let (ho, wo) = (out_side(h, s), out_side(w, s));
    let pad = (n * h * w) as i64;
    let mut idx = Vec::with_capacity(n * ho * wo * 9);
    for b in 0..n {
        for oy in 0..ho {
            for ox in 0..wo {
                for ky in 0..3 {
                    for kx in 0..3 {
                        let y = (oy * s + ky) as isize - 1;
                        let x = (ox * s + kx) as isize - 1;
                        idx.push(if y < 0 || x < 0 || y as usize >= h || x as usize >= w {
                            pad
                        } else {
                            ((b * h + y as usize) * w + x as usize) as i64
                        });
                    }
                }
            }
        }
    }
    idx
}

fn index_tensor(idx: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let n = idx.len();
    Tensor::from_data(TensorData::new(idx, [n]), device)
}

/// im2col by one row `select` on the NHWC matrix `x` `[n·h·w, c]` (with a zero row appended),
/// one GEMM, ReLU, norm on the `[n·ho·wo, c_out]` result.
fn select_nhwc(
    b: &Block,
    x: Tensor<2>,
    idx: Tensor<1, Int>,
    n: usize,
    ho: usize,
    wo: usize,
    norm: Norm,
) -> Tensor<2> {
    let [_, c] = x.dims();
    let device = x.device();
    let padded = Tensor::cat(vec![x, Tensor::zeros([1, c], &device)], 0);
    let cols = padded.select(0, idx).reshape([n * ho * wo, 9 * c]);
    let y = bias_relu(&b.conv, cols.matmul(nhwc_weight(&b.conv)));
    match norm {
        Norm::Batch => batch_norm_rows(&b.bn, y),
        Norm::BatchModule => b.bn.forward(y),
        Norm::Group => group_norm_rows(&b.gn, y, n),
        Norm::None => y,
    }
}

/// BatchNorm on the NHWC matrix `[rows, c]` from tensor primitives, as `nets.rs`: the
/// statistics are column means (no transpose of the activation, which `batch_norm_train` does
/// twice forward and twice backward); training mode on the autodiff device, running
/// statistics otherwise.
fn batch_norm_rows(bn: &BatchNorm, x: Tensor<2>) -> Tensor<2> {
    let gamma = bn.gamma.val().unsqueeze_dim::<2>(0);
    let beta = bn.beta.val().unsqueeze_dim::<2>(0);
    if x.device().is_autodiff() && bn.training.is_enabled() {
        // Shifted by an untracked first estimate of the mean, as `nets.rs` (accuracy).
        let shift = x.clone().detach().mean_dim(0);
        let shifted = x.sub(shift.clone());
        let offset = shifted.clone().mean_dim(0);
        let centred = shifted.sub(offset.clone());
        let mean = offset.add(shift);
        let var = centred.clone().square().mean_dim(0);
        let scale = var.clone().add_scalar(bn.epsilon).sqrt().recip().mul(gamma);
        let m = bn.momentum;
        let rm = bn.running_mean.value_sync().to_device(&mean.device());
        let rv = bn.running_var.value_sync().to_device(&mean.device());
        bn.running_mean.update(
            rm.mul_scalar(1.0 - m)
                .add(mean.detach().squeeze_dim(0).mul_scalar(m))
                .detach(),
        );
        bn.running_var.update(
            rv.mul_scalar(1.0 - m)
                .add(var.detach().squeeze_dim(0).mul_scalar(m))
                .detach(),
        );
        centred.mul(scale).add(beta)
    } else {
        let device = x.device();
        let mean = bn
            .running_mean
            .value()
            .to_device(&device)
            .unsqueeze_dim::<2>(0);
        let var = bn
            .running_var
            .value()
            .to_device(&device)
            .unsqueeze_dim::<2>(0);
        let scale = var.add_scalar(bn.epsilon).sqrt().recip().mul(gamma);
        let shift = beta.sub(mean.mul(scale.clone()));
        x.mul(scale).add(shift)
    }
}

/// GroupNorm with one group on the NHWC matrix `[n·h·w, c]` of `n` images.
fn group_norm_rows(gn: &GroupNorm, y: Tensor<2>, n: usize) -> Tensor<2> {
    let [rows, c] = y.dims();
    let per = y.reshape([n, rows / n * c]);
    let mean = per.clone().mean_dim(1);
    let centred = per.sub(mean);
    let var = centred.clone().square().mean_dim(1);
    let normed = centred
        .div(var.add_scalar(gn.epsilon).sqrt())
        .reshape([rows, c]);
    match (&gn.gamma, &gn.beta) {
        (Some(g), Some(be)) => normed
            .mul(g.val().unsqueeze_dim::<2>(0))
            .add(be.val().unsqueeze_dim::<2>(0)),
        _ => normed,
    }
}

fn nchw_to_rows(x: Tensor<4>) -> Tensor<2> {
    let [n, c, h, w] = x.dims();
    x.permute([0, 2, 3, 1]).reshape([n * h * w, c])
}

fn rows_to_nchw(x: Tensor<2>, n: usize, h: usize, w: usize) -> Tensor<4> {
    let [_, c] = x.dims();
    x.reshape([n, h, w, c]).permute([0, 3, 1, 2])
}

fn max_diff(a: Tensor<4>, b: Tensor<4>) -> f32 {
    let a = a.into_data().try_into_vec::<f32>().unwrap_or_default();
    let b = b.into_data().try_into_vec::<f32>().unwrap_or_default();
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn input(rng: &mut ChaCha8Rng, dims: [usize; 4], device: &Device) -> Tensor<4> {
    let n = dims.iter().product();
    Tensor::from_data(TensorData::new(random(rng, n, 1.0), dims), device)
}

// ---------------------------------------------------------------------------------------------

fn layers(batch: usize, px: usize) {
    let train = backend::train_device();
    let infer = backend::inference_device();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    println!(
        "layers: flex Conv2d blocks (conv → ReLU → BatchNorm, NCHW), {px} px, batch {batch}; ms per call, median of 7 rounds"
    );
    println!(
        "  {:<24} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "block", "fwd inf", "fwd ad", "bwd", "Adam", "BN f+b", "conv inf", "GEMM"
    );
    let mut sums = [0.0f64; 7];
    for (c_in, c_out, s, side) in layout(px) {
        let blk = block(&mut rng, c_in, c_out, s, &train);
        let valid = blk.valid();
        let x = input(&mut rng, [batch, c_in, side, side], &train);
        let xi = x.clone().inner();
        let o = out_side(side, s);
        let y_in = input(&mut rng, [batch, c_out, o, o], &train);
        let rows = batch * o * o;
        let a = Tensor::<2>::from_data(
            TensorData::new(random(&mut rng, rows * c_in * 9, 1.0), [rows, c_in * 9]),
            &infer,
        );
        let wm = Tensor::<2>::from_data(
            TensorData::new(random(&mut rng, c_in * 9 * c_out, 1.0), [c_in * 9, c_out]),
            &infer,
        );
        let mut model = blk.clone();
        let mut optim = AdamConfig::new().init();
        let grads_of = |m: &Block| {
            let g = flex_nchw(m, x.clone(), Norm::Batch).sum().backward();
            GradientsParams::from_grads(g, m)
        };
        let mut vs = vec![
            variant("fwd inf", || {
                black_box(flex_nchw(&valid, xi.clone(), Norm::Batch).into_data());
            }),
            variant("fwd ad", || {
                black_box(flex_nchw(&blk, x.clone(), Norm::Batch).into_data());
            }),
            variant("fwd+bwd", || {
                black_box(flex_nchw(&blk, x.clone(), Norm::Batch).sum().backward());
            }),
            variant("fwd+bwd+Adam", || {
                let g = grads_of(&model);
                model = optim.step(1e-4, model.clone(), g);
            }),
            variant("BN fwd+bwd", || {
                black_box(blk.bn.forward(y_in.clone()).sum().backward());
            }),
            variant("conv alone inf", || {
                black_box(valid.conv.forward(xi.clone()).into_data());
            }),
            variant("GEMM", || {
                black_box(a.clone().matmul(wm.clone()).into_data());
            }),
        ];
        let ms = interleaved(7, Duration::from_millis(60), &mut vs);
        let row = [
            ms[0],
            ms[1],
            ms[2] - ms[1],
            ms[3] - ms[2],
            ms[4],
            ms[5],
            ms[6],
        ];
        for (s, r) in sums.iter_mut().zip(row) {
            *s += r;
        }
        println!(
            "  {:<24} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
            format!("{c_in:>2}→{c_out:<2} s{s} {side:>3}px"),
            row[0],
            row[1],
            row[2],
            row[3],
            row[4],
            row[5],
            row[6]
        );
    }
    println!(
        "  {:<24} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
        "sum", sums[0], sums[1], sums[2], sums[3], sums[4], sums[5], sums[6]
    );
    println!(
        "  (bwd = fwd+bwd − fwd ad; Adam = fwd+bwd+Adam − fwd+bwd; BN f+b on the block's output shape; GEMM = the conv's arithmetic as one [B·Ho·Wo × 9C]·[9C × Cout] product)"
    );
}

fn forms(batch: usize, px: usize) {
    let train = backend::train_device();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    const NAMES: [&str; 5] = ["flex", "unfold", "slices", "select", "sel+BNp"];
    println!(
        "forms: one block (conv → ReLU → BatchNorm) per formulation, {px} px, batch {batch}; ms per call, median of 7 rounds"
    );
    println!(
        "  (flex: Conv2d NCHW; unfold: pad + 2 unfold NCHW; slices: pad + 9 strided slices + cat NHWC; select: one row select on NHWC rows; \
         the four with burn's BatchNorm module; sel+BNp: select with BatchNorm from primitives on the rows)"
    );
    let head: String = NAMES.iter().map(|n| format!(" {n:>8}")).collect();
    println!("  {:<20}{head} |{head} | max |Δ|", "block");
    println!(
        "  {:<20} {:>44} | {:>44} |",
        "", "forward (inference device)", "forward + backward (autodiff)"
    );
    let mut sums = [0.0f64; 10];
    for (c_in, c_out, s, side) in layout(px) {
        let blk = block(&mut rng, c_in, c_out, s, &train);
        let valid = blk.valid();
        let x = input(&mut rng, [batch, c_in, side, side], &train);
        let xi = x.clone().inner();
        let o = out_side(side, s);
        let x_nhwc = x
            .clone()
            .permute([0, 2, 3, 1])
            .reshape([batch, side, side, c_in]);
        let xi_nhwc = x_nhwc.clone().inner();
        let x_rows = nchw_to_rows(x.clone());
        let xi_rows = x_rows.clone().inner();
        let rows = im2col_rows(batch, side, side, s);
        let idx = index_tensor(rows.clone(), &train);
        let idx_i = index_tensor(rows, &backend::inference_device());
        // Check every formulation against flex (training forward: batch statistics).
        let reference = flex_nchw(&blk, x.clone(), Norm::Batch);
        let sel = |norm| {
            rows_to_nchw(
                select_nhwc(&blk, x_rows.clone(), idx.clone(), batch, o, o, norm),
                batch,
                o,
                o,
            )
        };
        let diff = [
            max_diff(reference.clone(), unfold_nchw(&blk, x.clone())),
            max_diff(
                reference.clone(),
                slices_nhwc(&blk, x_nhwc.clone()).permute([0, 3, 1, 2]),
            ),
            max_diff(reference.clone(), sel(Norm::BatchModule)),
            max_diff(reference, sel(Norm::Batch)),
        ]
        .into_iter()
        .fold(0.0, f32::max);
        let (v, b) = (&valid, &blk);
        let mut vs = vec![
            variant("flex fwd", || {
                black_box(flex_nchw(v, xi.clone(), Norm::Batch).into_data());
            }),
            variant("unfold fwd", || {
                black_box(unfold_nchw(v, xi.clone()).into_data());
            }),
            variant("slices fwd", || {
                black_box(slices_nhwc(v, xi_nhwc.clone()).into_data());
            }),
            variant("select fwd", || {
                let y = select_nhwc(
                    v,
                    xi_rows.clone(),
                    idx_i.clone(),
                    batch,
                    o,
                    o,
                    Norm::BatchModule,
                );
                black_box(y.into_data());
            }),
            variant("select+BNp fwd", || {
                let y = select_nhwc(v, xi_rows.clone(), idx_i.clone(), batch, o, o, Norm::Batch);
                black_box(y.into_data());
            }),
            variant("flex fwd+bwd", || {
                black_box(flex_nchw(b, x.clone(), Norm::Batch).sum().backward());
            }),
            variant("unfold fwd+bwd", || {
                black_box(unfold_nchw(b, x.clone()).sum().backward());
            }),
            variant("slices fwd+bwd", || {
                black_box(slices_nhwc(b, x_nhwc.clone()).sum().backward());
            }),
            variant("select fwd+bwd", || {
                let y = select_nhwc(
                    b,
                    x_rows.clone(),
                    idx.clone(),
                    batch,
                    o,
                    o,
                    Norm::BatchModule,
                );
                black_box(y.sum().backward());
            }),
            variant("select+BNp fwd+bwd", || {
                let y = select_nhwc(b, x_rows.clone(), idx.clone(), batch, o, o, Norm::Batch);
                black_box(y.sum().backward());
            }),
        ];
        let ms = interleaved(7, Duration::from_millis(60), &mut vs);
        for (s, r) in sums.iter_mut().zip(&ms) {
            *s += r;
        }
        let cells = |r: &[f64]| -> String { r.iter().map(|t| format!(" {t:>8.3}")).collect() };
        println!(
            "  {:<20}{} |{} | {diff:.1e}",
            format!("{c_in:>2}→{c_out:<2} s{s} {side:>3}px"),
            cells(&ms[..5]),
            cells(&ms[5..])
        );
        if c_in == 3 {
            println!(
                "  {:<20} (the net runs this block as a GEMM on im2col patches, see `stack`)",
                ""
            );
        }
    }
    let cells = |r: &[f64]| -> String { r.iter().map(|t| format!(" {t:>8.3}")).collect() };
    println!(
        "  {:<20}{} |{} |",
        "sum",
        cells(&sums[..5]),
        cells(&sums[5..])
    );
    // The index the select form needs, built per call instead of cached.
    let (_, _, s, side) = layout(px)[1];
    let infer = backend::inference_device();
    let mut vs = vec![variant(
        "build the im2col index of block 2 (per call)",
        || {
            black_box(index_tensor(im2col_rows(batch, side, side, s), &infer));
        },
    )];
    let ms = interleaved(5, Duration::from_millis(60), &mut vs);
    print_table("  index construction:", &vs, &ms);
}

fn norm(batch: usize, px: usize) {
    let train = backend::train_device();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    println!(
        "norm: the norm of each block alone on its output, {px} px, batch {batch}; ms per call, median of 7 rounds"
    );
    println!(
        "  {:<22} {:>8} {:>8} {:>8} | {:>8} {:>8} {:>8} | {:>8} {:>8} | {:>8}",
        "output",
        "BN 4D",
        "BN rows",
        "BN prim",
        "BN 4D",
        "BN rows",
        "BN prim",
        "GN 4D",
        "GN prim",
        "max |Δ|"
    );
    println!(
        "  {:<22} {:>26} | {:>26} | {:>17} |",
        "", "forward (inference)", "forward + backward", "fwd + bwd"
    );
    let mut sums = [0.0f64; 8];
    for (_, c, s, side) in layout(px) {
        let o = out_side(side, s);
        let blk = block(&mut rng, 1, c, 1, &train);
        // Running statistics away from (0, 1), so the inference forms do real work.
        let valid = {
            let v = blk.valid();
            let d = v.bn.gamma.device();
            v.bn.running_mean.update(Tensor::from_data(
                TensorData::new(random(&mut rng, c, 1.0), [c]),
                &d,
            ));
            v.bn.running_var.update(
                Tensor::from_data(TensorData::new(random(&mut rng, c, 1.0), [c]), &d)
                    .abs()
                    .add_scalar(0.5),
            );
            v
        };
        let x4 = input(&mut rng, [batch, c, o, o], &train);
        let xr = nchw_to_rows(x4.clone());
        let (x4i, xri) = (x4.clone().inner(), xr.clone().inner());
        let d_train = max_diff(
            blk.bn.forward(x4.clone()),
            rows_to_nchw(batch_norm_rows(&blk.bn, xr.clone()), batch, o, o),
        );
        let d_inf = max_diff(
            valid.bn.forward(x4i.clone()),
            rows_to_nchw(batch_norm_rows(&valid.bn, xri.clone()), batch, o, o),
        );
        let d_gn = max_diff(
            blk.gn.forward(x4.clone()),
            rows_to_nchw(group_norm_rows(&blk.gn, xr.clone(), batch), batch, o, o),
        );
        let mut vs = vec![
            variant("BN 4D inf", || {
                black_box(valid.bn.forward(x4i.clone()).into_data());
            }),
            variant("BN rows inf", || {
                black_box(valid.bn.forward(xri.clone()).into_data());
            }),
            variant("BN prim inf", || {
                black_box(batch_norm_rows(&valid.bn, xri.clone()).into_data());
            }),
            variant("BN 4D f+b", || {
                black_box(blk.bn.forward(x4.clone()).sum().backward());
            }),
            variant("BN rows f+b", || {
                black_box(blk.bn.forward(xr.clone()).sum().backward());
            }),
            variant("BN prim f+b", || {
                black_box(batch_norm_rows(&blk.bn, xr.clone()).sum().backward());
            }),
            variant("GN 4D f+b", || {
                black_box(blk.gn.forward(x4.clone()).sum().backward());
            }),
            variant("GN prim f+b", || {
                black_box(group_norm_rows(&blk.gn, xr.clone(), batch).sum().backward());
            }),
        ];
        let ms = interleaved(7, Duration::from_millis(50), &mut vs);
        for (s, r) in sums.iter_mut().zip(&ms) {
            *s += r;
        }
        println!(
            "  {:<22} {:>8.3} {:>8.3} {:>8.3} | {:>8.3} {:>8.3} {:>8.3} | {:>8.3} {:>8.3} | {:.1e}",
            format!("[{batch},{c},{o},{o}]"),
            ms[0],
            ms[1],
            ms[2],
            ms[3],
            ms[4],
            ms[5],
            ms[6],
            ms[7],
            d_train.max(d_inf).max(d_gn)
        );
    }
    println!(
        "  {:<22} {:>8.3} {:>8.3} {:>8.3} | {:>8.3} {:>8.3} {:>8.3} | {:>8.3} {:>8.3} |",
        "sum", sums[0], sums[1], sums[2], sums[3], sums[4], sums[5], sums[6], sums[7]
    );
    println!(
        "  (BN 4D: burn BatchNorm on NCHW; BN rows: burn BatchNorm on the NHWC matrix [B·H·W, C]; BN prim: column statistics from tensor primitives on that matrix)"
    );
}

/// The CNN forward in one of the two whole-net formulations: the first block on im2col patches
/// `[B·H₁·W₁, 27]` (as `nets.rs`), the others flex NCHW or NHWC select; returns `[B, C·h·w]`
/// flattened in (c, h, w) order.
fn cnn_forward(
    cnn: &Cnn,
    patches: Tensor<2>,
    batch: usize,
    px: usize,
    nhwc: Option<&[Tensor<1, Int>]>,
    norm: Norm,
) -> Tensor<2> {
    let mut blocks = cnn.blocks.iter();
    let Some(first) = blocks.next() else {
        return patches;
    };
    let side = out_side(px, first.stride);
    let [c_out, c_in, ..] = first.conv.weight.dims();
    let wt = first
        .conv
        .weight
        .val()
        .reshape([c_out, c_in * 9])
        .transpose();
    let y = bias_relu(&first.conv, patches.matmul(wt));
    match nhwc {
        None => {
            let x = rows_to_nchw(y, batch, side, side);
            let mut x = match norm {
                Norm::Batch | Norm::BatchModule => first.bn.forward(x),
                Norm::Group => first.gn.forward(x),
                Norm::None => x,
            };
            for b in blocks {
                x = flex_nchw(b, x, norm);
            }
            x.flatten(1, 3)
        }
        Some(idx) => {
            let mut x = match norm {
                Norm::Batch => batch_norm_rows(&first.bn, y),
                Norm::BatchModule => first.bn.forward(y),
                Norm::Group => group_norm_rows(&first.gn, y, batch),
                Norm::None => y,
            };
            let mut side = side;
            for (b, i) in blocks.zip(idx) {
                let o = out_side(side, b.stride);
                x = select_nhwc(b, x, i.clone(), batch, o, o, norm);
                side = o;
            }
            let [_, c] = x.dims();
            x.reshape([batch, side * side, c])
                .swap_dims(1, 2)
                .reshape([batch, c * side * side])
        }
    }
}

fn cnn(rng: &mut ChaCha8Rng, px: usize, device: &Device) -> Cnn {
    Cnn {
        blocks: layout(px)
            .into_iter()
            .map(|(c_in, c_out, s, _)| block(rng, c_in, c_out, s, device))
            .collect(),
    }
}

fn indices(batch: usize, px: usize, device: &Device) -> Vec<Tensor<1, Int>> {
    layout(px)
        .into_iter()
        .skip(1)
        .map(|(_, _, s, side)| index_tensor(im2col_rows(batch, side, side, s), device))
        .collect()
}

fn patches(rng: &mut ChaCha8Rng, batch: usize, px: usize, device: &Device) -> Tensor<2> {
    let s = hbl::rl::NetConfig::new().cnn_strides[0];
    let rows = batch * out_side(px, s) * out_side(px, s);
    Tensor::from_data(
        TensorData::new(
            (0..rows * 27).map(|_| rng.random::<f32>()).collect(),
            [rows, 27],
        ),
        device,
    )
}

fn stack(batch: usize, px: usize) {
    let train = backend::train_device();
    let infer = backend::inference_device();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let net = cnn(&mut rng, px, &train);
    let valid = net.valid();
    let p = patches(&mut rng, batch, px, &train);
    let pi = p.clone().inner();
    let idx = indices(batch, px, &train);
    let idx_i = indices(batch, px, &infer);
    for norm in [Norm::Batch, Norm::Group, Norm::None] {
        let a = cnn_forward(&net, p.clone(), batch, px, None, norm);
        let b = cnn_forward(&net, p.clone(), batch, px, Some(&idx), norm);
        let d = max_diff(a.unsqueeze::<4>(), b.unsqueeze::<4>());
        let label = match norm {
            Norm::Batch | Norm::BatchModule => "BatchNorm",
            Norm::Group => "GroupNorm(1)",
            Norm::None => "no norm",
        };
        let mut m_flex = net.clone();
        let mut m_nhwc = net.clone();
        let mut o_flex = AdamConfig::new().init();
        let mut o_nhwc = AdamConfig::new().init();
        let mut vs = vec![
            variant(format!("{label}: flex NCHW, inference forward"), || {
                black_box(cnn_forward(&valid, pi.clone(), batch, px, None, norm).into_data());
            }),
            variant(format!("{label}: NHWC select, inference forward"), || {
                black_box(
                    cnn_forward(&valid, pi.clone(), batch, px, Some(&idx_i), norm).into_data(),
                );
            }),
            variant(format!("{label}: flex NCHW, forward + backward"), || {
                black_box(
                    cnn_forward(&net, p.clone(), batch, px, None, norm)
                        .sum()
                        .backward(),
                );
            }),
            variant(format!("{label}: NHWC select, forward + backward"), || {
                black_box(
                    cnn_forward(&net, p.clone(), batch, px, Some(&idx), norm)
                        .sum()
                        .backward(),
                );
            }),
            variant(
                format!("{label}: flex NCHW, forward + backward + Adam"),
                || {
                    let g = cnn_forward(&m_flex, p.clone(), batch, px, None, norm)
                        .sum()
                        .backward();
                    let g = GradientsParams::from_grads(g, &m_flex);
                    m_flex = o_flex.step(1e-4, m_flex.clone(), g);
                },
            ),
            variant(
                format!("{label}: NHWC select, forward + backward + Adam"),
                || {
                    let g = cnn_forward(&m_nhwc, p.clone(), batch, px, Some(&idx), norm)
                        .sum()
                        .backward();
                    let g = GradientsParams::from_grads(g, &m_nhwc);
                    m_nhwc = o_nhwc.step(1e-4, m_nhwc.clone(), g);
                },
            ),
        ];
        let ms = interleaved(9, Duration::from_millis(150), &mut vs);
        print_table(
            &format!(
                "stack: the whole CNN, {px} px, batch {batch}, {label} (max |Δ| of the features {d:.1e}); median of 9 rounds"
            ),
            &vs,
            &ms,
        );
        // A DDQN update runs two inference forwards (targets) and one training step.
        println!(
            "  → per update (2 inference fwd + fwd/bwd/Adam): flex {:.2} ms, NHWC select {:.2} ms",
            2.0 * ms[0] + ms[4],
            2.0 * ms[1] + ms[5]
        );
    }
}

fn threads(batch: usize, px: usize) {
    let train = backend::train_device();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let net = cnn(&mut rng, px, &train);
    let p = patches(&mut rng, batch, px, &train);
    let idx = indices(batch, px, &train);
    println!(
        "threads: global rayon pool {} threads, {} logical CPUs",
        rayon::current_num_threads(),
        std::thread::available_parallelism().map_or(0, usize::from)
    );
    for (label, nhwc) in [("flex NCHW", None), ("NHWC select", Some(idx.as_slice()))] {
        let run = || {
            black_box(
                cnn_forward(&net, p.clone(), batch, px, nhwc, Norm::Batch)
                    .sum()
                    .backward(),
            );
        };
        run();
        let (w0, c0) = (Instant::now(), cpu_seconds());
        let mut n = 0;
        while w0.elapsed() < Duration::from_secs(2) {
            run();
            n += 1;
        }
        let wall = w0.elapsed().as_secs_f64();
        let cpu = cpu_seconds() - c0;
        println!(
            "  {label}: fwd+bwd {:.2} ms, CPU time / wall time {:.2} (2.0 = both cores busy)",
            1e3 * wall / f64::from(n),
            cpu / wall
        );
    }
    let pools: Vec<(usize, rayon::ThreadPool)> = [1, 2]
        .into_iter()
        .filter_map(|t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .ok()
                .map(|p| (t, p))
        })
        .collect();
    let mut vs = Vec::new();
    for (t, pool) in &pools {
        for (label, nhwc) in [("flex NCHW", None), ("NHWC select", Some(idx.as_slice()))] {
            let (net, p) = (&net, &p);
            vs.push(variant(
                format!("{label}, fwd+bwd in a pool of {t} thread(s)"),
                move || {
                    pool.install(|| {
                        black_box(
                            cnn_forward(net, p.clone(), batch, px, nhwc, Norm::Batch)
                                .sum()
                                .backward(),
                        );
                    })
                },
            ));
        }
    }
    let ms = interleaved(7, Duration::from_millis(150), &mut vs);
    print_table("  rayon pool size (median of 7 rounds):", &vs, &ms);
}

fn profile(batch: usize, px: usize) {
    let train = backend::train_device();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let net = cnn(&mut rng, px, &train);
    let p = patches(&mut rng, batch, px, &train);
    let idx = indices(batch, px, &train);
    let what = std::env::var("CONV_PROFILE").unwrap_or_else(|_| "select".into());
    let x4 = input(&mut rng, [batch, 8, 32, 32], &train);
    let xr = nchw_to_rows(x4.clone());
    let bn = &net.blocks[0].bn;
    let mut step: Box<dyn FnMut()> = match what.as_str() {
        "flex" => Box::new(|| {
            let x = cnn_forward(&net, p.clone(), batch, px, None, Norm::Batch);
            black_box(x.sum().backward());
        }),
        "bn4d" => Box::new(|| {
            black_box(bn.forward(x4.clone()).sum().backward());
        }),
        "qnet" => {
            use hbl::rl::nets::{ImageShape, NetInput, NetKind, QNet};
            let shape = ImageShape {
                channels: 3,
                height_px: px,
                width_px: px,
            };
            let c = hbl::rl::NetConfig::new();
            let q =
                QNet::new(NetKind::Image, &c, 6, 51, Some(shape), &mut rng, &train).expect("net");
            let p = p.clone();
            Box::new(move || {
                let (out, _) = q
                    .forward(NetInput {
                        state: None,
                        image: None,
                        patches: Some(p.clone()),
                    })
                    .expect("forward");
                black_box(out.sum().backward());
            })
        }
        "bnrows" => Box::new(|| {
            black_box(batch_norm_rows(bn, xr.clone()).sum().backward());
        }),
        _ => Box::new(|| {
            let x = cnn_forward(&net, p.clone(), batch, px, Some(&idx), Norm::Batch);
            black_box(x.sum().backward());
        }),
    };
    let start = Instant::now();
    let mut n = 0;
    while start.elapsed() < Duration::from_secs(10) {
        step();
        n += 1;
    }
    println!(
        "profile {what}: {n} steps, {:.3} ms each",
        1e3 * start.elapsed().as_secs_f64() / f64::from(n)
    );
}

/// The crate's `QNet` (the formulation in `nets.rs`): inference forward, training forward +
/// backward and + Adam, for each norm, interleaved in one process.
fn net(batch: usize, px: usize) {
    use hbl::rl::nets::{ImageShape, NetInput, NetKind, QNet};
    let train = backend::train_device();
    let infer = backend::inference_device();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let shape = ImageShape {
        channels: 3,
        height_px: px,
        width_px: px,
    };
    let p = patches(&mut rng, batch, px, &train);
    let pi = p.clone().inner();
    let input = |p: &Tensor<2>| NetInput {
        state: None,
        image: None,
        patches: Some(p.clone()),
    };
    let actions =
        Tensor::<2, Int>::from_data(TensorData::new(vec![3i64; batch], [batch, 1]), &train);
    let mut nets = Vec::new();
    for (label, norm) in [
        ("BatchNorm", hbl::rl::NormKind::Batch),
        ("LayerNorm", hbl::rl::NormKind::Layer),
        ("no norm", hbl::rl::NormKind::None),
    ] {
        let mut c = hbl::rl::NetConfig::new();
        c.norm = norm;
        let q = QNet::new(NetKind::Image, &c, 6, 51, Some(shape), &mut rng, &train).expect("net");
        nets.push((label, q));
    }
    let loss = |q: &QNet| {
        let (out, aux) = q.forward(input(&p)).expect("forward");
        let l = out.gather(1, actions.clone()).square().mean();
        match aux {
            Some(a) => l.add(a.square().mean()),
            None => l,
        }
    };
    let mut models: Vec<QNet> = nets.iter().map(|(_, q)| q.clone()).collect();
    let mut optims: Vec<_> = nets.iter().map(|_| AdamConfig::new().init()).collect();
    let valids: Vec<QNet> = nets.iter().map(|(_, q)| q.valid()).collect();
    let mut vs = Vec::new();
    for (((label, q), v), (m, o)) in nets
        .iter()
        .zip(&valids)
        .zip(models.iter_mut().zip(optims.iter_mut()))
    {
        let pi = &pi;
        vs.push(variant(format!("{label}: inference forward"), move || {
            black_box(v.forward(input(pi)).expect("forward").0.into_data());
        }));
        let loss = &loss;
        vs.push(variant(
            format!("{label}: training forward + backward"),
            move || {
                black_box(loss(q).backward());
            },
        ));
        vs.push(variant(format!("{label}: + Adam"), move || {
            let g = GradientsParams::from_grads(loss(m).backward(), &*m);
            *m = o.step(1e-4, m.clone(), g);
        }));
    }
    let ms = interleaved(9, Duration::from_millis(150), &mut vs);
    print_table(
        &format!("net: the crate's QNet (image, {px} px, batch {batch}); median of 9 rounds"),
        &vs,
        &ms,
    );
    for (i, (label, _)) in nets.iter().enumerate() {
        println!(
            "  → {label}: 2 inference forwards + training step = {:.2} ms",
            2.0 * ms[3 * i] + ms[3 * i + 2]
        );
    }
    let _ = infer;
}

fn state() {
    use hbl::rl::nets::{NetInput, NetKind, QNet};
    let train = backend::train_device();
    let infer = backend::inference_device();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let config = hbl::rl::NetConfig::new();
    let (b, sd, na) = (64, 6, 51);
    let online = QNet::new(NetKind::State, &config, sd, na, None, &mut rng, &train).expect("net");
    let valid = online.valid();
    let target = online.valid();
    let states: Vec<f32> = random(&mut rng, b * sd, 1.0);
    let input = |d: &Device| NetInput {
        state: Some(Tensor::from_data(
            TensorData::new(states.clone(), [b, sd]),
            d,
        )),
        image: None,
        patches: None,
    };
    let actions = Tensor::<2, Int>::from_data(TensorData::new(vec![3i64; b], [b, 1]), &train);
    let y = Tensor::<1>::from_data(TensorData::new(vec![0.1f32; b], [b]), &train);
    let mut model = online.clone();
    let mut optim = AdamConfig::new().init();
    let mut tgt = target.clone();
    let mv = online.valid();
    let mut vs = vec![
        variant("two inference forwards (targets), read back", || {
            let (a, _) = valid.forward(input(&infer)).expect("fwd");
            let (t, _) = target.forward(input(&infer)).expect("fwd");
            black_box((a.into_data(), t.into_data()));
        }),
        variant(
            "both target nets in one batched forward? (same net twice, 2B rows)",
            || {
                let x = Tensor::<2>::from_data(
                    TensorData::new([states.clone(), states.clone()].concat(), [2 * b, sd]),
                    &infer,
                );
                let (a, _) = valid
                    .forward(NetInput {
                        state: Some(x),
                        image: None,
                        patches: None,
                    })
                    .expect("fwd");
                black_box(a.into_data());
            },
        ),
        variant("train forward + loss + backward", || {
            let (q, _) = online.forward(input(&train)).expect("fwd");
            let loss = q
                .gather(1, actions.clone())
                .reshape([b])
                .sub(y.clone())
                .square()
                .mean();
            black_box(loss.backward());
        }),
        variant("train forward + loss + backward + Adam", || {
            let (q, _) = model.forward(input(&train)).expect("fwd");
            let loss = q
                .gather(1, actions.clone())
                .reshape([b])
                .sub(y.clone())
                .square()
                .mean();
            let g = GradientsParams::from_grads(loss.backward(), &model);
            model = optim.step(1e-4, model.clone(), g);
        }),
        variant("valid()", || {
            black_box(online.valid());
        }),
        variant("polyak update of the target", || {
            tgt = hbl::rl::ddqn::polyak_update(tgt.clone(), &mv, 0.005);
        }),
        variant("three scalar read-backs (q_sa, loss)", || {
            let t = Tensor::<1>::from_data(TensorData::new(vec![0.5f32; b], [b]), &infer);
            black_box(t.clone().into_data());
            black_box(t.clone().mean().into_data());
            black_box(t.mean().into_data());
        }),
    ];
    let ms = interleaved(9, Duration::from_millis(100), &mut vs);
    print_table(
        "state: pieces of a state-network update (batch 64, hidden 100-50, 51 actions); median of 9 rounds",
        &vs,
        &ms,
    );
}

fn main() {
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let want = |g: &str| filter.as_deref().is_none_or(|f| g.contains(f));
    let (batch, px) = (32, 64);
    println!(
        "burn Flex backend, {} rayon threads",
        rayon::current_num_threads()
    );
    if want("layers") {
        layers(batch, px);
    }
    if want("forms") {
        forms(batch, px);
    }
    if want("norm") {
        norm(batch, px);
    }
    if want("stack") {
        stack(batch, px);
    }
    if want("net") {
        net(batch, px);
    }
    if want("threads") {
        threads(batch, px);
    }
    if want("state") {
        state();
    }
    // Not in the default run: a 10 s loop of one training step for `perf record`.
    if filter.as_deref() == Some("profile") {
        profile(batch, px);
    }
}
