//! The Q-networks of the paper, one `QNet` type for the three observation modes.
//!
//! - `state`: s → hidden… → |A| (fully connected; the reference uses 100, 50).
//! - `image`: an 8-layer CNN (3×3 convolutions, padding 1, widths `base·2^i` capped at
//!   `cnn_max_width`, the paper's cap being 2048) → flatten → hidden… → |A|, and an auxiliary
//!   head from the last hidden layer regressing the true state (L2 loss).
//! - `mixed`: the CNN flattened through one layer of `branch_width`, a state branch of
//!   `branch_width`, concatenated → hidden… → |A|, with the same auxiliary head.
//!
//! Every hidden block is Linear/Conv → ReLU → norm (BatchNorm by default, as the reference
//! orders it; LayerNorm, or GroupNorm with one group on convolutions, as the option); the
//! output layers are bare Linear. Weights are drawn from the caller's seeded RNG with PyTorch's
//! default rule, U(−1/√fan_in, 1/√fan_in), so a seed fixes them whatever else runs.
//!
//! Images enter as `u8` RGB rows (HWC) and are scaled to [0, 1] in CHW order by
//! `frames_to_chw`.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{
    BatchNorm, BatchNormConfig, GroupNorm, GroupNormConfig, Initializer, LayerNorm,
    LayerNormConfig, Linear, PaddingConfig2d,
};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::RlError;
use super::config::{NetConfig, NormKind};
use crate::env::ObsMode;

/// Which inputs a network reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NetKind {
    State,
    Image,
    Mixed,
}

impl NetKind {
    pub fn from_mode(mode: ObsMode) -> Self {
        match mode {
            ObsMode::State => NetKind::State,
            ObsMode::Image => NetKind::Image,
            ObsMode::Mixed => NetKind::Mixed,
        }
    }

    pub fn has_image(self) -> bool {
        !matches!(self, NetKind::State)
    }

    pub fn has_state_input(self) -> bool {
        !matches!(self, NetKind::Image)
    }
}

/// Shape of image inputs: channels × height × width.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageShape {
    pub channels: usize,
    pub height_px: usize,
    pub width_px: usize,
}

/// One input batch, already on the device of the network that reads it.
#[derive(Debug, Clone)]
pub struct NetInput {
    /// `[B, state_dim]`.
    pub state: Option<Tensor<2>>,
    /// `[B, C, H, W]`, values in [0, 1].
    pub image: Option<Tensor<4>>,
    /// The first convolution's input patches `[B·H₁·W₁, C·9]` (`frames_to_patches`), used in
    /// place of `image` when present: the first layer then runs as one matrix product.
    pub patches: Option<Tensor<2>>,
}

/// Linear → ReLU → norm.
#[derive(Module, Debug)]
pub struct FcBlock {
    linear: Linear,
    bn: Option<BatchNorm>,
    ln: Option<LayerNorm>,
}

impl FcBlock {
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let x = relu(self.linear.forward(x));
        match (&self.bn, &self.ln) {
            (Some(bn), _) => bn.forward(x),
            (None, Some(ln)) => ln.forward(x),
            (None, None) => x,
        }
    }
}

/// Conv 3×3 → ReLU → norm.
#[derive(Module, Debug)]
pub struct ConvBlock {
    conv: Conv2d,
    bn: Option<BatchNorm>,
    gn: Option<GroupNorm>,
}

impl ConvBlock {
    fn norm(&self, x: Tensor<4>) -> Tensor<4> {
        match (&self.bn, &self.gn) {
            (Some(bn), _) => bn.forward(x),
            (None, Some(gn)) => gn.forward(x),
            (None, None) => x,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.norm(relu(self.conv.forward(x)))
    }

    /// The same block on im2col patches `[B·H₁·W₁, C·9]`: the convolution as one GEMM with
    /// its own weights (Flex's direct convolution for 3-channel inputs is ~20× slower than
    /// the GEMM of the same arithmetic; see `benches/learner.rs`).
    fn forward_patches(&self, patches: Tensor<2>, b: usize, h: usize, w: usize) -> Tensor<4> {
        let [c_out, c_in, kh, kw] = self.conv.weight.val().dims();
        let wt = self
            .conv
            .weight
            .val()
            .reshape([c_out, c_in * kh * kw])
            .transpose();
        let mut y = patches.matmul(wt);
        if let Some(bias) = &self.conv.bias {
            y = y.add(bias.val().unsqueeze_dim::<2>(0));
        }
        self.norm(relu(y.reshape([b, h, w, c_out]).permute([0, 3, 1, 2])))
    }
}

/// A Q-network: `forward` gives Q-values `[B, |A|]` and, where it has one, the auxiliary
/// state prediction `[B, state_dim]`.
#[derive(Module, Debug)]
pub struct QNet {
    convs: Vec<ConvBlock>,
    image_branch: Option<FcBlock>,
    state_branch: Option<FcBlock>,
    hidden: Vec<FcBlock>,
    q_head: Linear,
    aux_head: Option<Linear>,
    #[module(skip)]
    kind: NetKind,
    #[module(skip)]
    image: Option<ImageShape>,
    #[module(skip)]
    first_stride: usize,
}

/// PyTorch's default initialisation of a layer with `fan_in` inputs.
fn uniform(rng: &mut ChaCha8Rng, n: usize, fan_in: usize) -> Vec<f32> {
    let k = 1.0 / (fan_in.max(1) as f64).sqrt();
    (0..n).map(|_| rng.random_range(-k..k) as f32).collect()
}

fn linear(rng: &mut ChaCha8Rng, d_in: usize, d_out: usize, device: &Device) -> Linear {
    let w = uniform(rng, d_in * d_out, d_in);
    let b = uniform(rng, d_out, d_in);
    Linear {
        weight: Param::from_tensor(Tensor::from_data(TensorData::new(w, [d_in, d_out]), device)),
        bias: Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(b, [d_out]),
            device,
        ))),
    }
}

fn fc_block(
    rng: &mut ChaCha8Rng,
    d_in: usize,
    d_out: usize,
    norm: NormKind,
    device: &Device,
) -> FcBlock {
    FcBlock {
        linear: linear(rng, d_in, d_out, device),
        bn: (norm == NormKind::Batch).then(|| BatchNormConfig::new(d_out).init(device)),
        ln: (norm == NormKind::Layer).then(|| LayerNormConfig::new(d_out).init(device)),
    }
}

fn conv_block(
    rng: &mut ChaCha8Rng,
    c_in: usize,
    c_out: usize,
    stride: usize,
    norm: NormKind,
    device: &Device,
) -> ConvBlock {
    let mut conv = Conv2dConfig::new([c_in, c_out], [3, 3])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .with_initializer(Initializer::Zeros)
        .init(device);
    let fan_in = c_in * 9;
    conv.weight = Param::from_tensor(Tensor::from_data(
        TensorData::new(uniform(rng, c_out * fan_in, fan_in), [c_out, c_in, 3, 3]),
        device,
    ));
    conv.bias = Some(Param::from_tensor(Tensor::from_data(
        TensorData::new(uniform(rng, c_out, fan_in), [c_out]),
        device,
    )));
    ConvBlock {
        conv,
        bn: (norm == NormKind::Batch).then(|| BatchNormConfig::new(c_out).init(device)),
        gn: (norm == NormKind::Layer).then(|| GroupNormConfig::new(1, c_out).init(device)),
    }
}

/// Widths of the 8 convolutions: `base·2^i`, capped at `max`.
pub fn cnn_widths(config: &NetConfig) -> Vec<usize> {
    (0..config.cnn_strides.len())
        .map(|i| {
            config
                .cnn_base_width
                .saturating_mul(1 << i.min(30))
                .min(config.cnn_max_width)
        })
        .collect()
}

/// Spatial size after the CNN (3×3, padding 1: `out = (n − 1) / s + 1`).
pub fn cnn_output_side(side: usize, strides: &[usize]) -> usize {
    strides.iter().fold(side, |n, &s| (n.max(1) - 1) / s + 1)
}

impl QNet {
    /// A network of `kind` for `state_dim` inputs (and targets of the auxiliary head),
    /// `n_actions` outputs and, for image kinds, images of `image` shape.
    pub fn new(
        kind: NetKind,
        config: &NetConfig,
        state_dim: usize,
        n_actions: usize,
        image: Option<ImageShape>,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Self, RlError> {
        if state_dim == 0 || n_actions == 0 {
            return Err(RlError::Config(format!(
                "state_dim {state_dim} and n_actions {n_actions} must be positive"
            )));
        }
        let norm = config.norm;
        let mut convs = Vec::new();
        let mut features = 0;
        if kind.has_image() {
            let Some(shape) = image else {
                return Err(RlError::Config(format!(
                    "a {kind:?} network needs an image shape"
                )));
            };
            if shape.channels == 0 || shape.height_px < 8 || shape.width_px < 8 {
                return Err(RlError::Config(format!(
                    "image shape {shape:?} is too small"
                )));
            }
            let mut c_in = shape.channels;
            for (&c_out, &stride) in cnn_widths(config).iter().zip(&config.cnn_strides) {
                convs.push(conv_block(rng, c_in, c_out, stride, norm, device));
                c_in = c_out;
            }
            features = c_in
                * cnn_output_side(shape.height_px, &config.cnn_strides)
                * cnn_output_side(shape.width_px, &config.cnn_strides);
        }
        let (image_branch, state_branch, trunk_in) = match kind {
            NetKind::State => (None, None, state_dim),
            NetKind::Image => (None, None, features),
            NetKind::Mixed => (
                Some(fc_block(rng, features, config.branch_width, norm, device)),
                Some(fc_block(rng, state_dim, config.branch_width, norm, device)),
                2 * config.branch_width,
            ),
        };
        let mut hidden = Vec::new();
        let mut width = trunk_in;
        for &h in &config.hidden {
            hidden.push(fc_block(rng, width, h, norm, device));
            width = h;
        }
        let q_head = linear(rng, width, n_actions, device);
        let aux_head = (kind.has_image() && config.aux_weight > 0.0)
            .then(|| linear(rng, width, state_dim, device));
        Ok(Self {
            convs,
            image_branch,
            state_branch,
            hidden,
            q_head,
            aux_head,
            kind,
            image: if kind.has_image() { image } else { None },
            first_stride: config.cnn_strides.first().copied().unwrap_or(1),
        })
    }

    pub fn kind(&self) -> NetKind {
        self.kind
    }

    /// Stride of the first convolution (what `frames_to_patches` needs).
    pub fn first_stride(&self) -> usize {
        self.first_stride
    }

    pub fn has_aux_head(&self) -> bool {
        self.aux_head.is_some()
    }

    /// Running means and variances of every BatchNorm layer, concatenated (empty without
    /// BatchNorm); for tests and diagnostics.
    pub fn batch_norm_statistics(&self) -> Vec<f32> {
        let bns = self.convs.iter().filter_map(|b| b.bn.as_ref()).chain(
            self.image_branch
                .iter()
                .chain(&self.state_branch)
                .chain(&self.hidden)
                .filter_map(|b| b.bn.as_ref()),
        );
        let mut out = Vec::new();
        for bn in bns {
            for t in [bn.running_mean.value_sync(), bn.running_var.value_sync()] {
                out.extend(t.into_data().try_into_vec::<f32>().unwrap_or_default());
            }
        }
        out
    }

    /// Q-values `[B, |A|]` and the auxiliary state prediction, if the network has the head.
    pub fn forward(&self, input: NetInput) -> Result<(Tensor<2>, Option<Tensor<2>>), RlError> {
        let missing = |what: &str| {
            RlError::Observation(format!("a {:?} network needs {what} input", self.kind))
        };
        let image_features = if self.kind.has_image() {
            let mut blocks = self.convs.iter();
            let mut x = match (input.patches, self.image, self.convs.first()) {
                (Some(p), Some(shape), Some(first)) => {
                    let h = (shape.height_px - 1) / self.first_stride + 1;
                    let w = (shape.width_px - 1) / self.first_stride + 1;
                    let b = p.dims()[0] / (h * w).max(1);
                    blocks.next();
                    first.forward_patches(p, b, h, w)
                }
                _ => input.image.ok_or_else(|| missing("an image"))?,
            };
            for block in blocks {
                x = block.forward(x);
            }
            Some(x.flatten::<2>(1, 3))
        } else {
            None
        };
        let mut x = match self.kind {
            NetKind::State => input.state.ok_or_else(|| missing("a state"))?,
            NetKind::Image => image_features.ok_or_else(|| missing("an image"))?,
            NetKind::Mixed => {
                let (Some(ib), Some(sb)) = (&self.image_branch, &self.state_branch) else {
                    return Err(missing("branch"));
                };
                let img = ib.forward(image_features.ok_or_else(|| missing("an image"))?);
                let st = sb.forward(input.state.ok_or_else(|| missing("a state"))?);
                Tensor::cat(vec![img, st], 1)
            }
        };
        for block in &self.hidden {
            x = block.forward(x);
        }
        let aux = self.aux_head.as_ref().map(|h| h.forward(x.clone()));
        Ok((self.q_head.forward(x), aux))
    }
}

/// Builds the network input of a batch of observations on `device`: states `[B, state_dim]`
/// (when the network reads them) and first-layer patches of the frames (`frames_to_patches`
/// with `first_stride`, for image kinds), refusing observations whose shapes do not fit.
/// `scratch` is reused for the frame conversion.
pub fn observation_input<O: std::borrow::Borrow<crate::env::Observation>>(
    kind: NetKind,
    state_dim: usize,
    image: Option<ImageShape>,
    first_stride: usize,
    obs: &[O],
    device: &Device,
    scratch: &mut Vec<f32>,
) -> Result<NetInput, RlError> {
    let b = obs.len();
    let mut states = Vec::with_capacity(b * state_dim);
    for o in obs {
        let o = o.borrow();
        if o.state.len() != state_dim {
            return Err(RlError::Observation(format!(
                "state has {} values, the network reads {state_dim}",
                o.state.len()
            )));
        }
        states.extend_from_slice(&o.state);
    }
    let image_tensor = match (kind.has_image(), image) {
        (false, _) => None,
        (true, None) => {
            return Err(RlError::Observation(format!(
                "a {kind:?} network has no image shape"
            )));
        }
        (true, Some(s)) => {
            let mut slices = Vec::with_capacity(b);
            for o in obs {
                match &o.borrow().image {
                    Some(f)
                        if f.height_px as usize == s.height_px
                            && f.width_px as usize == s.width_px
                            && f.rgb.len() == 3 * s.height_px * s.width_px =>
                    {
                        slices.push(f.rgb.as_slice())
                    }
                    Some(f) => {
                        return Err(RlError::Observation(format!(
                            "frame {}×{} px, the network reads {}×{}",
                            f.width_px, f.height_px, s.width_px, s.height_px
                        )));
                    }
                    None => {
                        return Err(RlError::Observation(
                            "observation has no image; the network reads images".into(),
                        ));
                    }
                }
            }
            let rows = frames_to_patches(&slices, s.height_px, s.width_px, first_stride, scratch);
            Some(Tensor::from_data(
                TensorData::new(scratch.clone(), [rows, 27]),
                device,
            ))
        }
    };
    Ok(NetInput {
        state: kind
            .has_state_input()
            .then(|| Tensor::from_data(TensorData::new(states, [b, state_dim]), device)),
        image: None,
        patches: image_tensor,
    })
}

/// Writes the 3×3, padding-1 patches of `frames` (RGB rows, `u8`, HWC) seen by a first
/// convolution of `stride`, as rows `[B·H₁·W₁, 27]` in [0, 1] with columns in the order
/// (channel, ky, kx) of a `[c_out, 3, 3, 3]` convolution weight; returns the row count.
pub fn frames_to_patches(
    frames: &[&[u8]],
    height_px: usize,
    width_px: usize,
    stride: usize,
    out: &mut Vec<f32>,
) -> usize {
    let stride = stride.max(1);
    let ho = (height_px.max(1) - 1) / stride + 1;
    let wo = (width_px.max(1) - 1) / stride + 1;
    let rows = frames.len() * ho * wo;
    out.clear();
    out.resize(rows * 27, 0.0);
    let mut row = 0;
    for frame in frames {
        for oy in 0..ho {
            for ox in 0..wo {
                let dst = &mut out[row * 27..(row + 1) * 27];
                for ky in 0..3 {
                    let y = (oy * stride + ky) as isize - 1;
                    if y < 0 || y as usize >= height_px {
                        continue;
                    }
                    for kx in 0..3 {
                        let x = (ox * stride + kx) as isize - 1;
                        if x < 0 || x as usize >= width_px {
                            continue;
                        }
                        let src = (y as usize * width_px + x as usize) * 3;
                        if let Some(px) = frame.get(src..src + 3) {
                            let k = ky * 3 + kx;
                            dst[k] = f32::from(px[0]) / 255.0;
                            dst[9 + k] = f32::from(px[1]) / 255.0;
                            dst[18 + k] = f32::from(px[2]) / 255.0;
                        }
                    }
                }
                row += 1;
            }
        }
    }
    rows
}

/// Writes `frames` (RGB rows, `u8`, HWC) as one `[B, 3, H, W]` block of `f32` in [0, 1].
pub fn frames_to_chw(frames: &[&[u8]], height_px: usize, width_px: usize, out: &mut Vec<f32>) {
    let plane = height_px * width_px;
    out.clear();
    out.resize(frames.len() * 3 * plane, 0.0);
    for (b, frame) in frames.iter().enumerate() {
        let base = b * 3 * plane;
        let (r, rest) = out[base..base + 3 * plane].split_at_mut(plane);
        let (g, bl) = rest.split_at_mut(plane);
        for (p, px) in frame.chunks_exact(3).take(plane).enumerate() {
            r[p] = f32::from(px[0]) / 255.0;
            g[p] = f32::from(px[1]) / 255.0;
            bl[p] = f32::from(px[2]) / 255.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn cnn_shapes_follow_strides_and_cap() {
        let c = NetConfig::new();
        assert_eq!(cnn_widths(&c), vec![8, 16, 32, 32, 32, 32, 32, 32]);
        assert_eq!(cnn_output_side(64, &c.cnn_strides), 4);
        assert_eq!(cnn_output_side(224, &c.cnn_strides), 14);
        let c = crate::rl::DdqnConfig::paper().net;
        assert_eq!(cnn_widths(&c), vec![16, 32, 64, 128, 256, 512, 1024, 2048]);
        assert_eq!(cnn_output_side(224, &c.cnn_strides), 7);
        assert_eq!(cnn_output_side(64, &c.cnn_strides), 2);
        assert_eq!(cnn_output_side(84, &c.cnn_strides), 3);
    }

    #[test]
    fn every_kind_forwards_to_n_actions_and_aux() {
        let device = crate::rl::backend::inference_device();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let shape = ImageShape {
            channels: 3,
            height_px: 32,
            width_px: 32,
        };
        for (kind, norm) in [
            (NetKind::State, NormKind::Batch),
            (NetKind::Image, NormKind::Layer),
            (NetKind::Mixed, NormKind::Batch),
        ] {
            let mut c = NetConfig::new();
            c.norm = norm;
            let net = QNet::new(kind, &c, 6, 51, Some(shape), &mut rng, &device).expect("net");
            let input = NetInput {
                state: Some(Tensor::zeros([5, 6], &device)),
                image: Some(Tensor::zeros([5, 3, 32, 32], &device)),
                patches: None,
            };
            let (q, aux) = net.forward(input).expect("forward");
            assert_eq!(q.dims(), [5, 51]);
            assert_eq!(aux.map(|a| a.dims()), kind.has_image().then_some([5, 6]));
        }
    }

    #[test]
    fn the_patch_path_equals_the_convolution() {
        let device = crate::rl::backend::inference_device();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for stride in [1, 2] {
            let mut c = NetConfig::new();
            c.cnn_strides[0] = stride;
            let shape = ImageShape {
                channels: 3,
                height_px: 18,
                width_px: 14,
            };
            let net =
                QNet::new(NetKind::Image, &c, 6, 5, Some(shape), &mut rng, &device).expect("net");
            let frames: Vec<Vec<u8>> = (0..3)
                .map(|_| (0..18 * 14 * 3).map(|_| rng.random()).collect())
                .collect();
            let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
            let mut chw = Vec::new();
            frames_to_chw(&refs, 18, 14, &mut chw);
            let mut patches = Vec::new();
            let rows = frames_to_patches(&refs, 18, 14, stride, &mut patches);
            let image = Tensor::from_data(TensorData::new(chw, [3, 3, 18, 14]), &device);
            let patches = Tensor::from_data(TensorData::new(patches, [rows, 27]), &device);
            let a = net
                .forward(NetInput {
                    state: None,
                    image: Some(image),
                    patches: None,
                })
                .expect("conv")
                .0;
            let b = net
                .forward(NetInput {
                    state: None,
                    image: None,
                    patches: Some(patches),
                })
                .expect("gemm")
                .0;
            let (a, b) = (
                a.into_data().try_into_vec::<f32>().expect("a"),
                b.into_data().try_into_vec::<f32>().expect("b"),
            );
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-4, "stride {stride}: {x} vs {y}");
            }
        }
    }

    #[test]
    fn frames_become_planar_unit_floats() {
        let frame: Vec<u8> = vec![255, 0, 51, 0, 255, 102];
        let mut out = Vec::new();
        frames_to_chw(&[&frame], 1, 2, &mut out);
        assert_eq!(out, vec![1.0, 0.0, 0.0, 1.0, 0.2, 0.4]);
    }

    #[test]
    fn seeded_weights_are_reproducible() {
        let device = crate::rl::backend::inference_device();
        let make = || {
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            QNet::new(
                NetKind::State,
                &NetConfig::new(),
                6,
                5,
                None,
                &mut rng,
                &device,
            )
            .expect("net")
        };
        let x = || NetInput {
            state: Some(Tensor::ones([2, 6], &device)),
            image: None,
            patches: None,
        };
        let a = make().forward(x()).expect("a").0.into_data();
        let b = make().forward(x()).expect("b").0.into_data();
        assert_eq!(a, b);
    }
}
