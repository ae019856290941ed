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
//! - `state`: pieces of a state-network update (batch 64, hidden 100-50);
//! - `norm`: BatchNorm and GroupNorm of each block's output alone, NCHW and NHWC rows;
//! - `means`: column means of the NHWC rows, one `mean_dim(0)` or summed level by level;
//! - `select`: the im2col row select of each block alone, and its backward scatter-add;
//! - `gemm`: the three GEMMs of each block (forward, input and weight gradients);
//! - `net`: the crate's `QNet` (inference forward, training forward + backward, + Adam);
//! - `pair`: two learners' updates in turn and at once under `rayon::join` (does Flex leave
//!   the second core to a second update?);
//! - `profile` (only by that exact word): a 10 s loop of one step for `perf record`, the step
//!   chosen by `CONV_PROFILE` (`update`, `qnet`, `flex`, `select`, `bn4d`, `bnrows`, `meandim`).
//!
//! Other builds may run on the same machine: every comparison runs its variants interleaved,
//! round by round, in one process, and reports the median over the rounds.

/// The allocator of the `hbl` binary (`src/main.rs`), so that the figures are the binary's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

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
use hbl::rl::nets::{batch_norm_rows, column_mean, group_norm_rows};
use hbl::rl::replay::StepRecord;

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
    /// BatchNorm from primitives whatever the layout.
    BatchPrim,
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
        Norm::BatchPrim => batch_norm_nchw(&b.bn, y),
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
        Norm::Batch | Norm::BatchPrim => batch_norm_rows(&b.bn, y, [n, ho, wo]),
        Norm::BatchModule => b.bn.forward(y),
        Norm::Group => group_norm_rows(&b.gn, y, n),
        Norm::None => y,
    }
}

/// `batch_norm_rows` on NCHW: the statistics are means over W, then H, then images, no
/// transpose.
fn batch_norm_nchw(bn: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    let c = bn.gamma.dims()[0];
    let gamma = bn.gamma.val().reshape([1, c, 1, 1]);
    let beta = bn.beta.val().reshape([1, c, 1, 1]);
    let device = x.device();
    let mean3 = |t: Tensor<4>| t.mean_dim(3).mean_dim(2).mean_dim(0);
    if device.is_autodiff() && bn.training.is_enabled() {
        let shift = mean3(x.clone().detach());
        let shifted = x.sub(shift.clone());
        let offset = mean3(shifted.clone());
        let var = mean3(shifted.clone().square()).sub(offset.clone().square());
        let scale = var.clone().add_scalar(bn.epsilon).sqrt().recip().mul(gamma);
        let bias = beta.sub(offset.clone().mul(scale.clone()));
        let mean = offset.add(shift);
        let m = bn.momentum;
        let update = |running: Tensor<1>, batch: Tensor<4>| {
            running
                .to_device(&device)
                .mul_scalar(1.0 - m)
                .add(batch.detach().reshape([c]).mul_scalar(m))
                .detach()
        };
        bn.running_mean
            .update(update(bn.running_mean.value_sync(), mean));
        bn.running_var
            .update(update(bn.running_var.value_sync(), var));
        shifted.mul(scale).add(bias)
    } else {
        let mean = bn
            .running_mean
            .value()
            .to_device(&device)
            .reshape([1, c, 1, 1]);
        let var = bn
            .running_var
            .value()
            .to_device(&device)
            .reshape([1, c, 1, 1]);
        let scale = var.add_scalar(bn.epsilon).sqrt().recip().mul(gamma);
        let shift = beta.sub(mean.mul(scale.clone()));
        x.mul(scale).add(shift)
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

/// Per block of the default CNN: inference forward, training forward and its backward (timed
/// apart inside one call, so that no forward leaves its graph behind), the Adam step of the
/// block's parameters, and the block's BatchNorm alone (forward + backward); for the old
/// formulation (flex `Conv2d` + burn's BatchNorm on NCHW) and the new one (`nets.rs`: NHWC rows,
/// im2col select + GEMM, BatchNorm from primitives). Block inputs track gradients, as inside
/// the network, except the first block's (the image).
fn layers(batch: usize, px: usize) {
    let train = backend::train_device();
    let infer = backend::inference_device();
    println!(
        "layers: conv → ReLU → BatchNorm blocks, {px} px, batch {batch}; ms per call, median of 7 rounds"
    );
    for nhwc in [false, true] {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        println!(
            "  {}",
            if nhwc {
                "new: NHWC rows, im2col select + GEMM, BatchNorm from primitives"
            } else {
                "old: flex Conv2d + burn BatchNorm, NCHW"
            }
        );
        println!(
            "  {:<22} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "block", "fwd inf", "fwd train", "bwd", "Adam", "BN f+b"
        );
        let mut sums = [0.0f64; 5];
        for (k, (c_in, c_out, s, side)) in layout(px).into_iter().enumerate() {
            let blk = block(&mut rng, c_in, c_out, s, &train);
            let valid = blk.valid();
            let o = out_side(side, s);
            let x4 = input(&mut rng, [batch, c_in, side, side], &train);
            let xr = nchw_to_rows(x4.clone());
            let track = |t: Tensor<2>| if k == 0 { t } else { t.detach().require_grad() };
            let (x4t, xrt) = (
                if k == 0 {
                    x4.clone()
                } else {
                    x4.clone().require_grad()
                },
                track(xr.clone()),
            );
            let (x4i, xri) = (x4.inner(), xr.inner());
            let idx = index_tensor(im2col_rows(batch, side, side, s), &train);
            let idx_i = index_tensor(im2col_rows(batch, side, side, s), &infer);
            let y_rows = Tensor::<2>::from_data(
                TensorData::new(
                    random(&mut rng, batch * o * o * c_out, 1.0),
                    [batch * o * o, c_out],
                ),
                &train,
            )
            .require_grad();
            let y_4 = Tensor::<4>::from_data(
                rows_to_nchw(y_rows.clone().inner(), batch, o, o).into_data(),
                &train,
            )
            .require_grad();
            let fwd = |m: &Block, train_input: bool| -> Tensor<1> {
                match (nhwc, train_input) {
                    (false, true) => flex_nchw(m, x4t.clone(), Norm::Batch).sum().reshape([1]),
                    (false, false) => flex_nchw(m, x4i.clone(), Norm::Batch).sum().reshape([1]),
                    (true, true) => {
                        select_nhwc(m, xrt.clone(), idx.clone(), batch, o, o, Norm::Batch)
                            .sum()
                            .reshape([1])
                    }
                    (true, false) => {
                        select_nhwc(m, xri.clone(), idx_i.clone(), batch, o, o, Norm::Batch)
                            .sum()
                            .reshape([1])
                    }
                }
            };
            let split = std::cell::RefCell::new((Vec::new(), Vec::new()));
            let mut model = blk.clone();
            let mut optim = AdamConfig::new().init();
            let mut vs = vec![
                variant("fwd inf", || {
                    black_box(fwd(&valid, false).into_data());
                }),
                variant("fwd+bwd", || {
                    let t0 = Instant::now();
                    let l = fwd(&blk, true);
                    let _ = black_box(l.clone().into_data());
                    let t1 = Instant::now();
                    black_box(l.backward());
                    let t2 = Instant::now();
                    let mut sp = split.borrow_mut();
                    sp.0.push((t1 - t0).as_secs_f64() * 1e3);
                    sp.1.push((t2 - t1).as_secs_f64() * 1e3);
                }),
                variant("fwd+bwd+Adam", || {
                    let g = GradientsParams::from_grads(fwd(&model, true).backward(), &model);
                    model = optim.step(1e-4, model.clone(), g);
                }),
                variant("BN f+b", || {
                    if nhwc {
                        black_box(
                            batch_norm_rows(&blk.bn, y_rows.clone(), [batch, o, o])
                                .sum()
                                .backward(),
                        );
                    } else {
                        black_box(blk.bn.forward(y_4.clone()).sum().backward());
                    }
                }),
            ];
            let ms = interleaved(7, Duration::from_millis(60), &mut vs);
            let (f, b) = {
                let sp = split.borrow();
                (median(sp.0.clone()), median(sp.1.clone()))
            };
            let row = [ms[0], f, b, ms[2] - ms[1], ms[3]];
            for (s, r) in sums.iter_mut().zip(row) {
                *s += r;
            }
            println!(
                "  {:<22} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
                format!("{c_in:>2}→{c_out:<2} s{s} {side:>3}px"),
                row[0],
                row[1],
                row[2],
                row[3],
                row[4]
            );
        }
        println!(
            "  {:<22} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
            "sum", sums[0], sums[1], sums[2], sums[3], sums[4]
        );
    }
    println!(
        "  (fwd train includes reading the result back; Adam = (fwd+bwd+Adam) − (fwd+bwd); the net runs block 1 as a GEMM on patches, see `stack`)"
    );
}

fn forms(batch: usize, px: usize) {
    let train = backend::train_device();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    const NAMES: [&str; 6] = ["flex", "unfold", "slices", "select", "sel+BNp", "flex+BNp"];
    println!(
        "forms: one block (conv → ReLU → BatchNorm) per formulation, {px} px, batch {batch}, input gradient included; ms per call, median of 7 rounds"
    );
    println!(
        "  (flex: Conv2d NCHW; unfold: pad + 2 unfold NCHW; slices: pad + 9 strided slices + cat NHWC; select: one row select on NHWC rows; \
         the four with burn's BatchNorm module; sel+BNp: select with BatchNorm from primitives on the rows; flex+BNp: Conv2d NCHW with BatchNorm from primitives on NCHW)"
    );
    let head: String = NAMES.iter().map(|n| format!(" {n:>8}")).collect();
    println!("  {:<20}{head} |{head} | max |Δ|", "block");
    println!(
        "  {:<20} {:>53} | {:>53} |",
        "", "forward (inference device)", "forward + backward (autodiff)"
    );
    let mut sums = [0.0f64; 12];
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
        // Inputs as gradient-tracked leaves, as inside the network (the backward then computes
        // the input gradient too).
        let (x, x_nhwc, x_rows) = (
            x.require_grad(),
            x_nhwc.detach().require_grad(),
            x_rows.detach().require_grad(),
        );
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
            max_diff(reference.clone(), sel(Norm::Batch)),
            max_diff(reference, flex_nchw(&blk, x.clone(), Norm::BatchPrim)),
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
            variant("flex+BNp fwd", || {
                black_box(flex_nchw(v, xi.clone(), Norm::BatchPrim).into_data());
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
        vs.push(variant("flex+BNp fwd+bwd", || {
            black_box(flex_nchw(b, x.clone(), Norm::BatchPrim).sum().backward());
        }));
        let ms = interleaved(7, Duration::from_millis(60), &mut vs);
        for (s, r) in sums.iter_mut().zip(&ms) {
            *s += r;
        }
        let cells = |r: &[f64]| -> String { r.iter().map(|t| format!(" {t:>8.3}")).collect() };
        println!(
            "  {:<20}{} |{} | {diff:.1e}",
            format!("{c_in:>2}→{c_out:<2} s{s} {side:>3}px"),
            cells(&ms[..6]),
            cells(&ms[6..])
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
        // Inputs track gradients, as inside the network.
        let (x4, xr) = (x4.require_grad(), xr.detach().require_grad());
        let d_train = max_diff(
            blk.bn.forward(x4.clone()),
            rows_to_nchw(
                batch_norm_rows(&blk.bn, xr.clone(), [batch, o, o]),
                batch,
                o,
                o,
            ),
        );
        let d_inf = max_diff(
            valid.bn.forward(x4i.clone()),
            rows_to_nchw(
                batch_norm_rows(&valid.bn, xri.clone(), [batch, o, o]),
                batch,
                o,
                o,
            ),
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
                black_box(batch_norm_rows(&valid.bn, xri.clone(), [batch, o, o]).into_data());
            }),
            variant("BN 4D f+b", || {
                black_box(blk.bn.forward(x4.clone()).sum().backward());
            }),
            variant("BN rows f+b", || {
                black_box(blk.bn.forward(xr.clone()).sum().backward());
            }),
            variant("BN prim f+b", || {
                black_box(
                    batch_norm_rows(&blk.bn, xr.clone(), [batch, o, o])
                        .sum()
                        .backward(),
                );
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
                Norm::BatchPrim => batch_norm_nchw(&first.bn, x),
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
                Norm::Batch | Norm::BatchPrim => batch_norm_rows(&first.bn, y, [batch, side, side]),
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
    let groups: [(&str, Vec<(&str, bool, Norm)>); 3] = [
        (
            "BatchNorm",
            vec![
                ("flex NCHW + BatchNorm module", false, Norm::Batch),
                ("flex NCHW + BatchNorm primitives", false, Norm::BatchPrim),
                ("NHWC select + BatchNorm primitives", true, Norm::Batch),
            ],
        ),
        (
            "GroupNorm(1)",
            vec![
                ("flex NCHW + GroupNorm module", false, Norm::Group),
                ("NHWC select + GroupNorm primitives", true, Norm::Group),
            ],
        ),
        (
            "no norm",
            vec![
                ("flex NCHW", false, Norm::None),
                ("NHWC select", true, Norm::None),
            ],
        ),
    ];
    for (label, forms) in groups {
        let reference = cnn_forward(&net, p.clone(), batch, px, None, forms[0].2).unsqueeze::<4>();
        let mut vs = Vec::new();
        let mut diffs = Vec::new();
        for &(name, nhwc, norm) in &forms {
            let (ix, ix_i) = (nhwc.then_some(&idx[..]), nhwc.then_some(&idx_i[..]));
            diffs.push(max_diff(
                reference.clone(),
                cnn_forward(&net, p.clone(), batch, px, ix, norm).unsqueeze::<4>(),
            ));
            let (valid, pi, p, net) = (&valid, &pi, &p, &net);
            vs.push(variant(format!("{name}: inference forward"), move || {
                black_box(cnn_forward(valid, pi.clone(), batch, px, ix_i, norm).into_data());
            }));
            let mut model = net.clone();
            let mut optim = AdamConfig::new().init();
            vs.push(variant(
                format!("{name}: forward + backward + Adam"),
                move || {
                    let g = cnn_forward(&model, p.clone(), batch, px, ix, norm)
                        .sum()
                        .backward();
                    let g = GradientsParams::from_grads(g, &model);
                    model = optim.step(1e-4, model.clone(), g);
                },
            ));
        }
        let ms = interleaved(9, Duration::from_millis(150), &mut vs);
        print_table(
            &format!(
                "stack: the whole CNN, {px} px, batch {batch}, {label}, first block on patches; median of 9 rounds"
            ),
            &vs,
            &ms,
        );
        // A DDQN update runs two inference forwards (targets) and one training step.
        for (k, &(name, ..)) in forms.iter().enumerate() {
            println!(
                "  → {name}: 2 inference forwards + training step {:.2} ms (features differ from the first by {:.1e})",
                2.0 * ms[2 * k] + ms[2 * k + 1],
                diffs[k]
            );
        }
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

/// 6 state values, 51 actions.
fn bench_spec() -> hbl::spec::EnvSpec {
    use hbl::spec::{ActionDim, ActionSpec, EnvSpec};
    EnvSpec {
        name: "bench:conv".into(),
        version: 1,
        state_dim: 6,
        state_names: vec![],
        action: ActionSpec {
            dims: vec![ActionDim {
                name: "a".into(),
                bins: 51,
                low: -1.0,
                high: 1.0,
            }],
        },
        control_period_ns: 1,
        max_steps: 150,
        sim_state_fields: vec![],
    }
}

/// A DDQN learner (default config, image net at `px`, batch `batch`) whose replay holds 2,000
/// random transitions in episodes of 50, for network 0.
fn filled_learner(batch: usize, px: usize) -> hbl::rl::Ddqn {
    use hbl::env::{Frame, Observation};
    let spec = bench_spec();
    let mut config = hbl::rl::DdqnConfig::default();
    config.batch_size = batch;
    let kind = hbl::rl::NetKind::Image;
    let mut d = hbl::rl::Ddqn::new(&config, &spec, kind, Some((px, px)), 1).expect("learner");
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let obs = || Observation {
        state: (0..6).map(|_| rng.random_range(-1.0..1.0)).collect(),
        image: Some(Frame {
            width_px: px as u32,
            height_px: px as u32,
            channels: 3,
            pixels: (0..px * px * 3).map(|_| rng.random()).collect(),
        }),
    };
    add_synthetic_steps(&mut d, obs);
    d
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
        "update" => {
            let mut d = filled_learner(batch, px);
            Box::new(move || {
                black_box(d.update_net(0).expect("update"));
            })
        }
        "meandim" => {
            let x = Tensor::<2>::from_data(
                TensorData::new(random(&mut rng, 512 * 32, 1.0), [512, 32]),
                &train,
            )
            .require_grad();
            Box::new(move || {
                black_box(x.clone().mean_dim(0).sum().backward());
            })
        }
        "bnrows" => Box::new(|| {
            black_box(
                batch_norm_rows(bn, xr.clone(), [batch, 32, 32])
                    .sum()
                    .backward(),
            );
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

/// Column means of the NHWC rows of each block's output: one `mean_dim(0)`, or summed over x,
/// then y, then images (`column_mean`), forward and forward + backward.
fn means(batch: usize, px: usize) {
    let train = backend::train_device();
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    println!(
        "means: column means of each block's output rows, {px} px, batch {batch}; ms per call, median of 7 rounds"
    );
    println!(
        "  {:<22} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "rows", "dim0 fwd", "3lvl fwd", "2lvl fwd", "dim0 f+b", "3lvl f+b", "2lvl f+b"
    );
    for (_, c, s, side) in layout(px) {
        let o = out_side(side, s);
        let n = batch * o * o;
        let x = Tensor::<2>::from_data(
            TensorData::new(random(&mut rng, n * c, 1.0), [n, c]),
            &train,
        )
        .require_grad();
        let two = |x: Tensor<2>| {
            x.reshape([batch, o * o, c])
                .mean_dim(1)
                .mean_dim(0)
                .reshape([1, c])
        };
        // Forward-only calls on an untracked copy: a tracked forward without backward leaves
        // its graph to be cleaned up by the next backward, which then pays for all of them.
        let xi = x.clone().inner();
        let mut vs = vec![
            variant("dim0", || {
                black_box(xi.clone().mean_dim(0).into_data());
            }),
            variant("3lvl", || {
                black_box(column_mean(xi.clone(), [batch, o, o]).into_data());
            }),
            variant("2lvl", || {
                black_box(two(xi.clone()).into_data());
            }),
            variant("dim0 fb", || {
                black_box(x.clone().mean_dim(0).sum().backward());
            }),
            variant("3lvl fb", || {
                black_box(column_mean(x.clone(), [batch, o, o]).sum().backward());
            }),
            variant("2lvl fb", || {
                black_box(two(x.clone()).sum().backward());
            }),
        ];
        let ms = interleaved(7, Duration::from_millis(30), &mut vs);
        println!(
            "  {:<22} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
            format!("[{n}×{c}]"),
            ms[0],
            ms[1],
            ms[2],
            ms[3],
            ms[4],
            ms[5]
        );
    }
}

/// The im2col row select of each block alone: forward, and forward + backward (the backward is
/// a zero tensor and a scatter-add of 9·rows rows of C values), against the same scatter-add as
/// a plain loop.
fn select_cost(batch: usize, px: usize) {
    let train = backend::train_device();
    let infer = backend::inference_device();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    println!(
        "select: the im2col select of each block, {px} px, batch {batch}; ms per call, median of 7 rounds"
    );
    println!(
        "  {:<26} {:>9} {:>9} {:>11}",
        "block input [rows×C]", "fwd", "fwd+bwd", "plain loop"
    );
    for (c_in, _, s, side) in layout(px).into_iter().skip(1) {
        let n = batch * side * side;
        let x = Tensor::<2>::from_data(
            TensorData::new(random(&mut rng, n * c_in, 1.0), [n, c_in]),
            &train,
        )
        .require_grad();
        let rows = im2col_rows(batch, side, side, s);
        let idx = index_tensor(rows.clone(), &train);
        // Forward-only calls on the inference device: a forward on the autodiff device without
        // a backward leaves graph entries that the next backward pays to clean up.
        let (xi, idx_i) = (x.clone().inner(), index_tensor(rows.clone(), &infer));
        let o = out_side(side, s);
        let g: Vec<f32> = random(&mut rng, rows.len() * c_in, 1.0);
        let mut acc = vec![0.0f32; (n + 1) * c_in];
        let mut vs = vec![
            variant("fwd", || {
                let p = Tensor::cat(vec![xi.clone(), Tensor::zeros([1, c_in], &infer)], 0);
                black_box(p.select(0, idx_i.clone()).into_data());
            }),
            variant("fwd+bwd", || {
                let p = Tensor::cat(vec![x.clone(), Tensor::zeros([1, c_in], &train)], 0);
                let cols = p.select(0, idx.clone()).reshape([batch * o * o, 9 * c_in]);
                black_box(cols.sum().backward());
            }),
            variant("loop", || {
                acc.iter_mut().for_each(|v| *v = 0.0);
                for (r, &i) in rows.iter().enumerate() {
                    let dst = &mut acc[i as usize * c_in..(i as usize + 1) * c_in];
                    for (d, v) in dst.iter_mut().zip(&g[r * c_in..(r + 1) * c_in]) {
                        *d += v;
                    }
                }
                black_box(&acc);
            }),
        ];
        let ms = interleaved(7, Duration::from_millis(40), &mut vs);
        println!(
            "  {:<26} {:>9.3} {:>9.3} {:>11.3}",
            format!("[{n}×{c_in}] s{s}"),
            ms[0],
            ms[1],
            ms[2]
        );
    }
}

/// The three GEMMs of each block's im2col formulation (forward, input gradient, weight
/// gradient), as the autodiff backward runs them (transposed views), and the weight gradient
/// with a contiguous transpose first.
fn gemm(batch: usize, px: usize) {
    let infer = backend::inference_device();
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    println!(
        "gemm: the im2col GEMMs of each block, {px} px, batch {batch}; ms per call, median of 7 rounds"
    );
    println!(
        "  {:<22} {:>9} {:>9} {:>9} {:>9}",
        "block [rows×9C→C']", "forward", "dX=dY·Wᵀ", "dW=Xᵀ·dY", "dW, Xᵀ copied"
    );
    let mut sums = [0.0; 4];
    for (c_in, c_out, s, side) in layout(px) {
        let o = out_side(side, s);
        let rows = batch * o * o;
        let k = 9 * c_in;
        let t = |r, c, rng: &mut ChaCha8Rng| {
            Tensor::<2>::from_data(TensorData::new(random(rng, r * c, 1.0), [r, c]), &infer)
        };
        let (x, w, dy) = (
            t(rows, k, &mut rng),
            t(k, c_out, &mut rng),
            t(rows, c_out, &mut rng),
        );
        let mut vs = vec![
            variant("fwd", || {
                black_box(x.clone().matmul(w.clone()).into_data());
            }),
            variant("dx", || {
                black_box(dy.clone().matmul(w.clone().transpose()).into_data());
            }),
            variant("dw", || {
                black_box(x.clone().transpose().matmul(dy.clone()).into_data());
            }),
            variant("dw copied", || {
                let xt = x.clone().transpose().reshape([k, rows]);
                black_box(xt.matmul(dy.clone()).into_data());
            }),
        ];
        let ms = interleaved(7, Duration::from_millis(40), &mut vs);
        for (s, m) in sums.iter_mut().zip(&ms) {
            *s += m;
        }
        println!(
            "  {:<22} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
            format!("[{rows}×{k}→{c_out}]"),
            ms[0],
            ms[1],
            ms[2],
            ms[3]
        );
    }
    println!(
        "  {:<22} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
        "sum", sums[0], sums[1], sums[2], sums[3]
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
    let twin = nets[0].1.clone();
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
    // The default net's update-equivalent with the two target forwards run on a scoped thread
    // beside the training forward (which stays on this thread: BatchNorm's running statistics
    // are kept per thread).
    {
        let (q, v) = (&nets[0].1, &valids[0]);
        let target = v.clone();
        let (pi, loss) = (&pi, &loss);
        vs.push(variant(
            "BatchNorm: update-equivalent, sequential",
            move || {
                black_box(v.forward(input(pi)).expect("forward").0.into_data());
                black_box(target.forward(input(pi)).expect("forward").0.into_data());
                black_box(loss(q).backward());
            },
        ));
        let target = v.clone();
        vs.push(variant(
            "BatchNorm: update-equivalent, targets on a thread beside",
            move || {
                std::thread::scope(|s| {
                    let t = s.spawn(|| {
                        black_box(v.forward(input(pi)).expect("forward").0.into_data());
                        black_box(target.forward(input(pi)).expect("forward").0.into_data());
                    });
                    let l = loss(q);
                    let _ = t.join();
                    black_box(l.backward());
                })
            },
        ));
        let target = v.clone();
        vs.push(variant(
            "BatchNorm: update-equivalent, each target on its own thread",
            move || {
                std::thread::scope(|s| {
                    let a = s.spawn(|| black_box(v.forward(input(pi)).expect("fwd").0.into_data()));
                    let b = s
                        .spawn(|| black_box(target.forward(input(pi)).expect("fwd").0.into_data()));
                    let l = loss(q);
                    let _ = (a.join(), b.join());
                    black_box(l.backward());
                })
            },
        ));
    }
    // The two online networks of DDQN trained one after the other, or at once on two threads.
    {
        let (a, b) = (&nets[0].1, &twin);
        let loss = &loss;
        vs.push(variant(
            "BatchNorm: two training steps, one after the other",
            move || {
                black_box(loss(a).backward());
                black_box(loss(b).backward());
            },
        ));
        vs.push(variant(
            "BatchNorm: two training steps on two threads",
            move || {
                std::thread::scope(|s| {
                    let t = s.spawn(|| {
                        black_box(loss(b).backward());
                    });
                    black_box(loss(a).backward());
                    let _ = t.join();
                })
            },
        ));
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

/// A state-network learner of `config` whose replay holds 2,000 random transitions.
/// 2,000 steps of `obs()` observations (action 3, reward 0.5, episodes of 50) into `d`.
fn add_synthetic_steps(d: &mut hbl::rl::Ddqn, mut obs: impl FnMut() -> hbl::env::Observation) {
    let mut o = obs();
    for t in 0..2000u64 {
        let next = obs();
        let step = StepRecord {
            obs: &o,
            action: 3,
            reward: 0.5,
            next_obs: &next,
            terminated: t % 50 == 49,
            truncated: false,
        };
        d.add_transition(0, 2 * (t / 50), step).expect("add");
        o = next;
    }
}

fn filled_state_learner(config: &hbl::rl::DdqnConfig) -> hbl::rl::Ddqn {
    use hbl::env::Observation;
    let mut d = hbl::rl::Ddqn::new(config, &bench_spec(), hbl::rl::NetKind::State, None, 1)
        .expect("learner");
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let obs = || Observation {
        state: (0..6).map(|_| rng.random_range(-1.0..1.0)).collect(),
        image: None,
    };
    add_synthetic_steps(&mut d, obs);
    d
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
    // Whole updates of the learner, default config (Huber, gradient clipping 10) and without
    // clipping / with MSE, interleaved.
    let learners: Vec<(String, std::cell::RefCell<hbl::rl::Ddqn>)> = [
        ("default (Huber, clip 10)", 10.0, hbl::rl::LossKind::Huber),
        ("no gradient clipping", 0.0, hbl::rl::LossKind::Huber),
        ("MSE, no clipping", 0.0, hbl::rl::LossKind::Mse),
    ]
    .into_iter()
    .map(|(label, clip, loss)| {
        let mut c = hbl::rl::DdqnConfig::default();
        c.batch_size = 64;
        c.grad_clip_norm = clip;
        c.loss = loss;
        (
            label.to_string(),
            std::cell::RefCell::new(filled_state_learner(&c)),
        )
    })
    .collect();
    let mut vs = vec![
        variant("two inference forwards (targets), read back", || {
            let (a, _) = valid.forward(input(&infer)).expect("fwd");
            let (t, _) = target.forward(input(&infer)).expect("fwd");
            black_box((a.into_data(), t.into_data()));
        }),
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
        variant(
            "train forward + Huber (abs/clamp_max form) + backward",
            || {
                let (q, _) = online.forward(input(&train)).expect("fwd");
                let td = q.gather(1, actions.clone()).reshape([b]).sub(y.clone());
                let a = td.abs();
                let c = a.clone().clamp_max(1.0);
                let l = c
                    .clone()
                    .square()
                    .mul_scalar(0.5)
                    .add(a.sub(c).mul_scalar(1.0))
                    .mean();
                black_box(l.backward());
            },
        ),
        variant(
            "train forward + Huber (c·(td − c/2), c = clamp(td)) + backward",
            || {
                let (q, _) = online.forward(input(&train)).expect("fwd");
                let td = q.gather(1, actions.clone()).reshape([b]).sub(y.clone());
                let c = td.clone().clamp(-1.0, 1.0);
                let l = c.clone().mul(td.sub(c.mul_scalar(0.5))).mean();
                black_box(l.backward());
            },
        ),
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
    for (label, d) in &learners {
        vs.push(variant(format!("Ddqn::update_net, {label}"), move || {
            black_box(d.borrow_mut().update_net(0).expect("update"));
        }));
    }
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
    // `CONV_PX=224` runs the groups at another image size.
    let px = std::env::var("CONV_PX")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64);
    let batch = 32;
    println!(
        "burn {} backend, {} rayon threads",
        backend::name(),
        rayon::current_num_threads()
    );
    let groups: [(&str, fn(usize, usize)); 11] = [
        ("layers", layers),
        ("forms", forms),
        ("norm", norm),
        ("stack", stack),
        ("means", means),
        ("select", select_cost),
        ("gemm", gemm),
        ("net", net),
        ("threads", threads),
        ("state", |_, _| state()),
        ("pair", pair),
    ];
    for (name, group) in groups {
        if want(name) {
            group(batch, px);
        }
    }

    // Not in the default run: a 10 s loop of one training step for `perf record`.
    if filter.as_deref() == Some("profile") {
        profile(batch, px);
    }
}

/// Two independent learners' updates one after the other, and at once under `rayon::join`:
/// does Flex leave the second core to a second update?
fn pair(batch: usize, px: usize) {
    let mut a = filled_learner(batch, px);
    let mut b = filled_learner(batch, px);
    let mut sa = filled_state_learner(&hbl::rl::DdqnConfig::default());
    let mut sb = filled_state_learner(&hbl::rl::DdqnConfig::default());
    let a = std::cell::RefCell::new(&mut a);
    let b = std::cell::RefCell::new(&mut b);
    let sa = std::cell::RefCell::new(&mut sa);
    let sb = std::cell::RefCell::new(&mut sb);
    let mut vs = vec![
        variant("image: two updates in turn", || {
            black_box(a.borrow_mut().update_net(0).expect("update"));
            black_box(b.borrow_mut().update_net(0).expect("update"));
        }),
        variant("image: two updates in rayon::join", || {
            let (mut x, mut y) = (a.borrow_mut(), b.borrow_mut());
            let (x, y): (&mut hbl::rl::Ddqn, &mut hbl::rl::Ddqn) = (&mut x, &mut y);
            black_box(rayon::join(
                || x.update_net(0).is_ok(),
                || y.update_net(0).is_ok(),
            ));
        }),
        variant("state: two updates in turn", || {
            black_box(sa.borrow_mut().update_net(0).expect("update"));
            black_box(sb.borrow_mut().update_net(0).expect("update"));
        }),
        variant("state: two updates in rayon::join", || {
            let (mut x, mut y) = (sa.borrow_mut(), sb.borrow_mut());
            let (x, y): (&mut hbl::rl::Ddqn, &mut hbl::rl::Ddqn) = (&mut x, &mut y);
            black_box(rayon::join(
                || x.update_net(0).is_ok(),
                || y.update_net(0).is_ok(),
            ));
        }),
    ];
    let ms = interleaved(7, Duration::from_millis(300), &mut vs);
    print_table("pair: ms per two updates", &vs, &ms);
}
