//! Learner throughput on the Flex CPU backend: DDQN updates/s of the state network (batch 64)
//! and of the image network at 64×64 and 224×224 (batch 32), act-forward latency for 8
//! environments, and where an update's time goes (target forwards, training forward + backward,
//! optimiser step, soft target update, `.valid()` copies; convolutions alone).
//!
//! Run with `cargo bench --bench learner` (`-- WORD` runs only groups whose name contains
//! WORD: state, image64, image224, channels, act, parts, conv; `channels` is the image net at
//! 64 px reading 3 (mono), 4 (mono + depth) and 6 (stereo) input channels, batch 32). An
//! "update" is one gradient step of one Q-network including its double-Q target computation
//! and soft target update; a training call of the paper's DDQN (`Ddqn::update`) is two of them,
//! one per network, which for image networks run at once on two threads. updates/s counts the
//! updates of training calls; "one net alone" is the time of one `update_net` call.
//! `HBL_BENCH_DEVICE=cuda[:N]` with `--features cuda` runs it on a GPU (`scripts/bench-gpu.sh`);
//! every timed call ends by waiting for the GPU's queued work, so that work is inside its time.

/// The allocator of the `hbl` binary (`src/main.rs`), so that the figures are the binary's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::hint::black_box;
use std::time::{Duration, Instant};

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Int, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use hbl::env::{Frame, Observation};
use hbl::rl::nets::{ImageShape, NetInput, NetKind, QNet};
use hbl::rl::replay::StepRecord;
use hbl::rl::{Ddqn, DdqnConfig, backend};
use hbl::spec::{ActionDim, ActionSpec, EnvSpec};

fn spec(state_dim: u32, bins: u32) -> EnvSpec {
    EnvSpec {
        name: "bench:learner".into(),
        version: 1,
        state_dim,
        state_names: vec![],
        action: ActionSpec {
            dims: vec![ActionDim {
                name: "a".into(),
                bins,
                low: -1.0,
                high: 1.0,
            }],
        },
        control_period_ns: 1,
        max_steps: 150,
        sim_state_fields: vec![],
    }
}

fn observation(rng: &mut ChaCha8Rng, state_dim: usize, px: Option<usize>) -> Observation {
    observation_c(rng, state_dim, px, 3)
}

fn observation_c(
    rng: &mut ChaCha8Rng,
    state_dim: usize,
    px: Option<usize>,
    channels: usize,
) -> Observation {
    Observation {
        state: (0..state_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect(),
        image: px.map(|n| Frame {
            width_px: n as u32,
            height_px: n as u32,
            channels: channels as u32,
            pixels: (0..n * n * channels).map(|_| rng.random()).collect(),
        }),
    }
}

/// A learner whose replay holds `n` random transitions in episodes of 50.
fn filled(config: &DdqnConfig, kind: NetKind, px: Option<usize>, n: usize) -> Ddqn {
    filled_c(config, kind, px, 3, n)
}

/// `filled` with images of `channels` channels.
fn filled_c(
    config: &DdqnConfig,
    kind: NetKind,
    px: Option<usize>,
    channels: usize,
    n: usize,
) -> Ddqn {
    let spec = spec(6, 51);
    let image = px.map(|p| ImageShape {
        channels,
        height_px: p,
        width_px: p,
    });
    let mut d = Ddqn::with_image_shape(config, &spec, kind, image, 1).expect("learner");
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut obs = observation_c(&mut rng, 6, px, channels);
    for t in 0..n {
        let next = observation_c(&mut rng, 6, px, channels);
        let end = t % 50 == 49;
        d.add_transition(
            0,
            (t / 50) as u64,
            StepRecord {
                obs: &obs,
                action: rng.random_range(0..51),
                reward: rng.random_range(-1.0..1.0),
                next_obs: &next,
                terminated: end,
                truncated: false,
            },
        )
        .expect("add");
        obs = if end {
            observation_c(&mut rng, 6, px, channels)
        } else {
            next
        };
    }
    d
}

/// Runs `f` until `budget` has passed (at least `min_iters` times) and returns calls/s. On a
/// GPU each call ends by waiting for the device's queued work, so that work is inside its time.
fn rate(budget: Duration, min_iters: u32, mut f: impl FnMut()) -> f64 {
    let on_gpu = backend::selected() != backend::DeviceChoice::Cpu;
    let mut call = || {
        f();
        if on_gpu {
            backend::inference_device().sync().expect("GPU sync");
        }
    };
    call();
    let start = Instant::now();
    let mut n = 0u32;
    while n < min_iters || start.elapsed() < budget {
        call();
        n += 1;
    }
    f64::from(n) / start.elapsed().as_secs_f64()
}

/// Prints the updates/s of the training call `Ddqn::update` (one step of each network; image
/// networks' steps run at once) and the ms of one network's step alone (`update_net`).
fn updates_per_s(
    name: &str,
    config: &DdqnConfig,
    kind: NetKind,
    px: Option<usize>,
    budget: Duration,
    min_iters: u32,
) {
    let mut d = filled(config, kind, px, 2000);
    let mut per_call = 0;
    let calls = rate(budget, min_iters, || {
        per_call = black_box(d.update().expect("update")).updates;
    });
    assert_eq!(per_call, 2, "both networks have data");
    let one = rate(budget, min_iters, || {
        black_box(d.update_net(0).expect("update"));
    });
    let r = calls * per_call as f64;
    println!(
        "{name:<50} {r:>8.1} updates/s {:>9.3} ms/update | one net alone {:>9.3} ms",
        1e3 / r,
        1e3 / one
    );
}

fn parts(
    name: &str,
    config: &DdqnConfig,
    kind: NetKind,
    px: Option<usize>,
    batch: usize,
    budget: Duration,
) {
    let device = backend::train_device();
    let infer = backend::inference_device();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let image = px.map(|p| ImageShape {
        channels: 3,
        height_px: p,
        width_px: p,
    });
    let online = QNet::new(kind, &config.net, 6, 51, image, &mut rng, &device).expect("net");
    let target = online.valid();
    let mk = |dev: &burn::tensor::Device| NetInput {
        state: Some(Tensor::from_data(
            TensorData::new(vec![0.5f32; batch * 6], [batch, 6]),
            dev,
        )),
        image: None,
        patches: px.map(|p| {
            let side = (p - 1) / config.net.cnn_strides[0] + 1;
            let rows = batch * side * side;
            Tensor::from_data(TensorData::new(vec![0.5f32; rows * 27], [rows, 27]), dev)
        }),
    };
    let actions =
        Tensor::<2, Int>::from_data(TensorData::new(vec![3i64; batch], [batch, 1]), &device);
    let y = Tensor::<1>::from_data(TensorData::new(vec![0.1f32; batch], [batch]), &device);
    let fwd_infer = rate(budget, 3, || {
        let (q, _) = target.forward(mk(&infer)).expect("fwd");
        black_box(q.into_data());
    });
    let fwd_bwd = rate(budget, 3, || {
        let (q, _) = online.forward(mk(&device)).expect("fwd");
        let loss = q
            .gather(1, actions.clone())
            .reshape([batch])
            .sub(y.clone())
            .square()
            .mean();
        black_box(loss.backward());
    });
    let mut optim = AdamConfig::new().init();
    let mut model = online.clone();
    let step = rate(budget, 3, || {
        let (q, _) = model.forward(mk(&device)).expect("fwd");
        let loss = q
            .gather(1, actions.clone())
            .reshape([batch])
            .sub(y.clone())
            .square()
            .mean();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(1e-4, model.clone(), grads);
    });
    let valid = rate(budget, 3, || {
        black_box(model.valid());
    });
    let mv = model.valid();
    let mut t = target.clone();
    let polyak = rate(budget, 3, || {
        t = hbl::rl::ddqn::polyak_update(t.clone(), &mv, 0.005);
    });
    let ms = |r: f64| 1e3 / r;
    println!(
        "{name:<44} inference fwd {:.3} ms | train fwd+bwd {:.3} ms | fwd+bwd+Adam {:.3} ms | valid() {:.3} ms | polyak {:.3} ms",
        ms(fwd_infer),
        ms(fwd_bwd),
        ms(step),
        ms(valid),
        ms(polyak)
    );
}

/// Time of the convolutions alone (inference and training) at one resolution.
fn conv_only(px: usize, batch: usize, widths: &[(usize, usize, usize)], budget: Duration) {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    let device = backend::train_device();
    let mut side = px;
    let mut total_fwd = 0.0;
    let mut total_bwd = 0.0;
    for &(c_in, c_out, stride) in widths {
        let conv = Conv2dConfig::new([c_in, c_out], [3, 3])
            .with_stride([stride, stride])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&device);
        let x = Tensor::<4>::from_data(
            TensorData::new(
                vec![0.5f32; batch * c_in * side * side],
                [batch, c_in, side, side],
            ),
            &device,
        );
        let out = (side - 1) / stride + 1;
        let flops = 2.0 * (batch * out * out * c_in * c_out * 9) as f64;
        let cv = conv.valid();
        let xi = x.clone().inner();
        let f = rate(budget, 3, || {
            black_box(cv.forward(xi.clone()).into_data());
        });
        let fb = rate(budget, 3, || {
            black_box(conv.forward(x.clone()).sum().backward());
        });
        // The same arithmetic as one GEMM on an im2col-shaped matrix: what the convolution
        // would cost without layout changes and im2col.
        let infer = backend::inference_device();
        let a = Tensor::<2>::from_data(
            TensorData::new(
                vec![0.5f32; batch * out * out * c_in * 9],
                [batch * out * out, c_in * 9],
            ),
            &infer,
        );
        let w = Tensor::<2>::from_data(
            TensorData::new(vec![0.5f32; c_in * 9 * c_out], [c_in * 9, c_out]),
            &infer,
        );
        let g = rate(budget, 3, || {
            black_box(a.clone().matmul(w.clone()).into_data());
        });
        total_fwd += 1.0 / f;
        total_bwd += 1.0 / fb;
        println!(
            "  conv {c_in:>4}→{c_out:<4} s{stride} {side:>3}px: fwd {:>7.3} ms ({:>5.1} GFLOP/s)  fwd+bwd {:>7.3} ms ({:>5.1} GFLOP/s)  same-size GEMM {:>7.3} ms ({:>5.1} GFLOP/s, im2col [{}×{}])",
            1e3 / f,
            flops / 1e9 * f,
            1e3 / fb,
            3.0 * flops / 1e9 * fb,
            1e3 / g,
            flops / 1e9 * g,
            batch * out * out,
            c_in * 9
        );
        side = out;
    }
    println!(
        "  all convolutions at {px}px, batch {batch}: fwd {:.2} ms, fwd+bwd {:.2} ms",
        1e3 * total_fwd,
        1e3 * total_bwd
    );
}

fn main() {
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let want = |g: &str| filter.as_deref().is_none_or(|f| g.contains(f));
    let budget = Duration::from_secs(3);
    // HBL_BENCH_DEVICE=cuda[:N] (a build with the `cuda` feature): the learner on a GPU.
    if let Ok(text) = std::env::var("HBL_BENCH_DEVICE") {
        let device: backend::DeviceChoice = text.parse().expect("HBL_BENCH_DEVICE");
        backend::select(device).expect("HBL_BENCH_DEVICE");
    }
    println!(
        "burn {} backend on {}, {} rayon threads",
        backend::name(),
        backend::selected(),
        rayon::current_num_threads()
    );

    let mut state = DdqnConfig::default();
    state.batch_size = 64;
    let mut image = DdqnConfig::default();
    image.batch_size = 32;
    let mut paper_image = DdqnConfig::paper();
    paper_image.batch_size = 32;

    if want("state") {
        updates_per_s(
            "state net (default 100-50, batch 64)",
            &state,
            NetKind::State,
            None,
            budget,
            20,
        );
        let mut p = DdqnConfig::paper();
        p.batch_size = 64;
        updates_per_s(
            "state net (paper config, batch 64)",
            &p,
            NetKind::State,
            None,
            budget,
            20,
        );
        let mut l = state.clone();
        l.net.norm = hbl::rl::NormKind::Batch;
        updates_per_s(
            "state net (BatchNorm, batch 64)",
            &l,
            NetKind::State,
            None,
            budget,
            20,
        );
        let mut wide = state.clone();
        wide.net.hidden = vec![256, 256];
        updates_per_s(
            "state net (256-256, batch 64)",
            &wide,
            NetKind::State,
            None,
            budget,
            20,
        );
    }
    if want("image64") {
        updates_per_s(
            "image net 64px (default: base 8, cap 32, batch 32)",
            &image,
            NetKind::Image,
            Some(64),
            budget,
            5,
        );
        updates_per_s(
            "mixed net 64px (default, batch 32)",
            &image,
            NetKind::Mixed,
            Some(64),
            budget,
            5,
        );
        for (label, norm) in [
            ("image net 64px (BatchNorm)", hbl::rl::NormKind::Batch),
            ("image net 64px (default, no norm)", hbl::rl::NormKind::None),
        ] {
            let mut c = image.clone();
            c.net.norm = norm;
            updates_per_s(label, &c, NetKind::Image, Some(64), budget, 5);
        }
        let mut c = image.clone();
        c.net.cnn_base_width = 16;
        c.net.cnn_max_width = 64;
        c.net.cnn_strides = vec![2, 1, 2, 1, 2, 1, 2, 2];
        updates_per_s(
            "image net 64px (base 16, cap 64, paper strides)",
            &c,
            NetKind::Image,
            Some(64),
            budget,
            3,
        );
    }
    if want("channels") {
        use hbl::env::ImageInput;
        for input in [ImageInput::Mono, ImageInput::MonoDepth, ImageInput::Stereo] {
            let channels = input.channels() as usize;
            let mut d = filled_c(&image, NetKind::Image, Some(64), channels, 2000);
            let first = d.online(0).first_conv_in_channels();
            assert_eq!(first, Some(channels));
            let r = 2.0
                * rate(budget, 5, || {
                    black_box(d.update().expect("update"));
                });
            let name = format!("image net 64px, {channels} ch ({input}), batch 32");
            println!(
                "{name:<44} {r:>10.1} updates/s   {:>9.3} ms/update",
                1e3 / r
            );
        }
    }
    if want("image224") {
        updates_per_s(
            "image net 224px (default, batch 32)",
            &image,
            NetKind::Image,
            Some(224),
            budget,
            2,
        );
        updates_per_s(
            "image net 224px (paper: cap 2048, batch 32)",
            &paper_image,
            NetKind::Image,
            Some(224),
            Duration::from_secs(1),
            1,
        );
    }
    if want("act") {
        for (name, config, kind, px) in [
            (
                "act latency, 8 envs, state net",
                &state,
                NetKind::State,
                None,
            ),
            (
                "act latency, 8 envs, image 64px",
                &image,
                NetKind::Image,
                Some(64),
            ),
            (
                "act latency, 8 envs, image 224px (default)",
                &image,
                NetKind::Image,
                Some(224),
            ),
        ] {
            let mut d = filled(config, kind, px, 10);
            let mut rng = ChaCha8Rng::seed_from_u64(4);
            let obs: Vec<Observation> = (0..8).map(|_| observation(&mut rng, 6, px)).collect();
            let r = rate(budget, 5, || {
                black_box(d.act(&obs).expect("act"));
            });
            println!("{name:<44} {:>9.3} ms per batched forward of 8", 1e3 / r);
        }
    }
    if want("parts") {
        parts(
            "parts: state net default 100-50 batch 64",
            &state,
            NetKind::State,
            None,
            64,
            budget,
        );
        let mut p = DdqnConfig::paper();
        p.batch_size = 64;
        parts(
            "parts: state net paper config batch 64",
            &p,
            NetKind::State,
            None,
            64,
            budget,
        );
        parts(
            "parts: image net 64px default batch 32",
            &image,
            NetKind::Image,
            Some(64),
            32,
            budget,
        );
    }
    if want("conv") {
        let widths = |cfg: &DdqnConfig| {
            let w = hbl::rl::nets::cnn_widths(&cfg.net);
            let mut c_in = 3;
            let mut v = Vec::new();
            for (c, s) in w.iter().zip(&cfg.net.cnn_strides) {
                v.push((c_in, *c, *s));
                c_in = *c;
            }
            v
        };
        println!("convolutions of the default CNN (base 8, cap 32), 64 px, batch 32:");
        conv_only(64, 32, &widths(&image), Duration::from_millis(800));
        let mut wide = image.clone();
        wide.net.cnn_base_width = 16;
        wide.net.cnn_max_width = 64;
        wide.net.cnn_strides = vec![2, 1, 2, 1, 2, 1, 2, 2];
        println!("convolutions of a wider CNN (base 16, cap 64, paper strides), 64 px, batch 32:");
        conv_only(64, 32, &widths(&wide), Duration::from_millis(800));
    }
}
