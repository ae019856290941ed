//! The Q-networks of the paper, one `QNet` type for the three observation modes.
//!
//! - `state`: s → hidden… → |A| (fully connected; the reference uses 100, 50).
//! - `image`: a CNN of one 3×3 convolution per `cnn_strides` entry, 8 by default (padding 1,
//!   widths `base·2^i` capped at `cnn_max_width`, the paper's cap being 2048) → flatten →
//!   hidden… → |A|, and an auxiliary
//!   head from the last hidden layer regressing the true state (L2 loss).
//! - `mixed`: the CNN flattened through one layer of `branch_width`, a state branch of
//!   `branch_width`, concatenated → hidden… → |A|, with the same auxiliary head.
//! - With `freeze_encoder` (image and mixed): the CNN flattened through one layer of
//!   `branch_width` (the image branch, in image mode too) is the encoder; the auxiliary head
//!   reads its output and the Q path (every hidden layer, as deep as the state network's) a
//!   detached copy, so the encoder learns from the state loss alone (the reference's
//!   `--freeze`); a fine-tuned one (`with_q_training_encoder`) lets the Q loss train it
//!   too. `encode` and `q_from_encoded` are the two halves, for a fixed encoder's cached
//!   features.
//!
//! Every hidden block is Linear/Conv → ReLU → norm (LayerNorm by default, or GroupNorm with
//! one group on convolutions; BatchNorm, which the reference orders the same way, as the
//! option); the output layers are bare Linear. Weights are drawn from the caller's seeded RNG with PyTorch's
//! default rule, U(−1/√fan_in, 1/√fan_in), so a seed fixes them whatever else runs.
//!
//! Images enter as `u8` rows of C interleaved channels (HWC: 3 mono RGB, 6 stereo, 4 mono +
//! depth; `env::image`) and are scaled to [0, 1] in CHW order by `frames_to_chw`, or into the
//! first convolution's `C·9`-column patches by `frames_to_patches`.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{
    BatchNorm, BatchNormConfig, GroupNorm, GroupNormConfig, Initializer, LayerNorm,
    LayerNormConfig, Linear, PaddingConfig2d,
};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Int, Tensor, TensorData};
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

/// Conv 3×3 (padding 1) → ReLU → norm, on the NHWC activation matrix `[B·H·W, C]` (one row
/// per pixel, rows in (image, y, x) order).
///
/// The convolution runs as im2col + one GEMM built from burn tensor ops: one row `select` of
/// the input matrix with a zero row appended (the padding) gives the `[B·H'·W', 9·C]` patch
/// matrix, which multiplies the weight as a `[9·C, C_out]` matrix. BatchNorm and GroupNorm
/// are computed from tensor primitives on the same matrix (per-column statistics, no
/// transpose). Parameters, running statistics and records are those of the `Conv2d`,
/// `BatchNorm` and `GroupNorm` modules, and the results equal them within float rounding
/// (tested); on Flex this is about twice as fast as those modules on NCHW, whose norms
/// transpose every activation and whose convolution backward runs as a transposed and a
/// dilated convolution (docs/experiments.md, "Why convolutions are slow on flex";
/// `benches/conv.rs`).
#[derive(Module, Debug)]
pub struct ConvBlock {
    conv: Conv2d,
    bn: Option<BatchNorm>,
    gn: Option<GroupNorm>,
}

/// Side of a 3×3, padding-1 convolution's output.
fn conv_out(side: usize, stride: usize) -> usize {
    (side.max(1) - 1) / stride.max(1) + 1
}

/// Row indices of the im2col of `images` NHWC images of `h`×`w` for a 3×3, padding-1
/// convolution of `stride`: `[images·H'·W'·9]` in (image, y', x', ky, kx) order, indexing the
/// rows `[images·h·w, C]` of the input with one zero row appended (index `images·h·w`), which
/// the taps outside the image read.
fn im2col_rows(images: usize, h: usize, w: usize, stride: usize) -> Vec<i64> {
    let (ho, wo) = (conv_out(h, stride), conv_out(w, stride));
    let pad = (images * h * w) as i64;
    let mut idx = Vec::with_capacity(images * ho * wo * 9);
    for b in 0..images {
        for oy in 0..ho {
            for ox in 0..wo {
                for ky in 0..3 {
                    let y = (oy * stride + ky).checked_sub(1).filter(|&y| y < h);
                    for kx in 0..3 {
                        let x = (ox * stride + kx).checked_sub(1).filter(|&x| x < w);
                        idx.push(match (y, x) {
                            (Some(y), Some(x)) => ((b * h + y) * w + x) as i64,
                            _ => pad,
                        });
                    }
                }
            }
        }
    }
    idx
}

/// Im2col indices kept per (device, autodiff, images, h, w, stride): a network sees a handful
/// of shapes (the acting batch, the training batch), and building the index costs about as
/// much as the row select it drives.
type IndexKey = (Device, bool, usize, usize, usize, usize);
static IM2COL_CACHE: std::sync::Mutex<Vec<(IndexKey, Tensor<1, Int>)>> =
    std::sync::Mutex::new(Vec::new());
const IM2COL_CACHE_LEN: usize = 32;

fn im2col_index(
    images: usize,
    h: usize,
    w: usize,
    stride: usize,
    device: &Device,
) -> Tensor<1, Int> {
    let key = (device.clone(), device.is_autodiff(), images, h, w, stride);
    let cache = IM2COL_CACHE.lock();
    if let Ok(cache) = &cache
        && let Some((_, t)) = cache.iter().find(|(k, _)| *k == key)
    {
        return t.clone();
    }
    drop(cache);
    let idx = im2col_rows(images, h, w, stride);
    let n = idx.len();
    let t = Tensor::<1, Int>::from_data(TensorData::new(idx, [n]), device);
    if let Ok(mut cache) = IM2COL_CACHE.lock() {
        if cache.len() >= IM2COL_CACHE_LEN {
            cache.remove(0);
        }
        cache.push((key, t.clone()));
    }
    t
}

/// Column means `[1, C]` of the rows `x` `[b·h·w, C]` of `b` images of h×w (`hw`): Flex sums
/// a column sequentially down the rows, so the sum runs over x, then y, then images, which keeps
/// the rounding near (√w + √h + √b)·ε rather than √(b·h·w)·ε.
pub fn column_mean(x: Tensor<2>, [b, h, w]: [usize; 3]) -> Tensor<2> {
    let [n, c] = x.dims();
    if b * h * w != n {
        return x.mean_dim(0);
    }
    x.reshape([b, h, w, c])
        .mean_dim(2)
        .mean_dim(1)
        .mean_dim(0)
        .reshape([1, c])
}

/// BatchNorm of the rows `x` `[b·h·w, C]` of `b` images of h×w (`shape`) per column, with `bn`'s
/// parameters and running statistics and its rules: batch statistics (biased variance) and a
/// momentum update of the running ones in a training forward (autodiff device, layer not
/// frozen), running statistics otherwise.
pub fn batch_norm_rows(bn: &BatchNorm, x: Tensor<2>, shape: [usize; 3]) -> Tensor<2> {
    let gamma = bn.gamma.val().unsqueeze_dim::<2>(0);
    let beta = bn.beta.val().unsqueeze_dim::<2>(0);
    let device = x.device();
    if device.is_autodiff() && bn.training.is_enabled() {
        // Statistics of the values shifted by an untracked first estimate of the mean: their
        // rounding is then relative to σ rather than to |mean| (which normalising by a small
        // σ would amplify), and E[s²] − E[s]² has nothing to cancel. The shift is a constant,
        // so the gradient is that of the plain formula.
        let shift = column_mean(x.clone().detach(), shape);
        let shifted = x.sub(shift.clone());
        let offset = column_mean(shifted.clone(), shape);
        let var = column_mean(shifted.clone().square(), shape).sub(offset.clone().square());
        let scale = var.clone().add_scalar(bn.epsilon).sqrt().recip().mul(gamma);
        let bias = beta.sub(offset.clone().mul(scale.clone()));
        let mean = offset.add(shift);
        let m = bn.momentum;
        let update = |running: Tensor<1>, batch: Tensor<2>| {
            running
                .to_device(&device)
                .mul_scalar(1.0 - m)
                .add(batch.detach().squeeze_dim::<1>(0).mul_scalar(m))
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

/// GroupNorm of the rows `x` `[images·H·W, C]` of `images` images with `gn`'s parameters, for
/// one group (`conv_block` builds no other): statistics over each image's H·W·C values.
pub fn group_norm_rows(gn: &GroupNorm, x: Tensor<2>, images: usize) -> Tensor<2> {
    let [rows, c] = x.dims();
    let per_image = x.reshape([images, rows / images.max(1) * c]);
    let mean = per_image.clone().mean_dim(1);
    let centred = per_image.sub(mean);
    let var = centred.clone().square().mean_dim(1);
    let normed = centred
        .div(var.add_scalar(gn.epsilon).sqrt())
        .reshape([rows, c]);
    match (&gn.gamma, &gn.beta) {
        (Some(g), Some(b)) if gn.affine => normed
            .mul(g.val().unsqueeze_dim::<2>(0))
            .add(b.val().unsqueeze_dim::<2>(0)),
        _ => normed,
    }
}

impl ConvBlock {
    fn stride(&self) -> usize {
        self.conv.stride[0]
    }

    /// ReLU(y + bias) → norm, on the output rows of `shape` = [images, h, w].
    fn activate(&self, y: Tensor<2>, shape: [usize; 3]) -> Tensor<2> {
        let y = match &self.conv.bias {
            Some(bias) => y.add(bias.val().unsqueeze_dim::<2>(0)),
            None => y,
        };
        let y = relu(y);
        match (&self.bn, &self.gn) {
            (Some(bn), _) => batch_norm_rows(bn, y, shape),
            (None, Some(gn)) => group_norm_rows(gn, y, shape[0]),
            (None, None) => y,
        }
    }

    /// The block on the rows `x` `[images·h·w, C]`; returns the output rows and their h, w.
    fn forward_rows(
        &self,
        x: Tensor<2>,
        images: usize,
        h: usize,
        w: usize,
    ) -> (Tensor<2>, usize, usize) {
        let [_, c_in] = x.dims();
        let [c_out, _, kh, kw] = self.conv.weight.dims();
        let s = self.stride();
        let (ho, wo) = (conv_out(h, s), conv_out(w, s));
        let device = x.device();
        let padded = Tensor::cat(vec![x, Tensor::zeros([1, c_in], &device)], 0);
        let patches = padded
            .select(0, im2col_index(images, h, w, s, &device))
            .reshape([images * ho * wo, kh * kw * c_in]);
        // [c_out, c_in, ky, kx] → rows (ky, kx, c_in), the columns of `patches`.
        let weight = self
            .conv
            .weight
            .val()
            .permute([2, 3, 1, 0])
            .reshape([kh * kw * c_in, c_out]);
        let y = self.activate(patches.matmul(weight), [images, ho, wo]);
        (y, ho, wo)
    }

    /// The block on im2col patches `[images·H₁·W₁, C·9]` (`frames_to_patches`, columns in
    /// (channel, ky, kx) order; `shape` = [images, H₁, W₁]): one GEMM with the weight as
    /// `[C·9, C_out]`; returns the rows.
    fn forward_patches(&self, patches: Tensor<2>, shape: [usize; 3]) -> Tensor<2> {
        let [c_out, c_in, kh, kw] = self.conv.weight.dims();
        let weight = self
            .conv
            .weight
            .val()
            .reshape([c_out, c_in * kh * kw])
            .transpose();
        self.activate(patches.matmul(weight), shape)
    }

    /// The same block through burn's `Conv2d` and norm modules on NCHW: the reference the
    /// tests hold `forward_rows` to.
    #[cfg(test)]
    fn forward_nchw(&self, x: Tensor<4>) -> Tensor<4> {
        let y = relu(self.conv.forward(x));
        match (&self.bn, &self.gn) {
            (Some(bn), _) => bn.forward(y),
            (None, Some(gn)) => gn.forward(y),
            (None, None) => y,
        }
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
    /// The auxiliary head reads the encoder's output and the Q path a detached copy of it
    /// (`NetConfig::freeze_encoder`).
    #[module(skip)]
    freeze_encoder: bool,
    /// A frozen encoder's Q path reads its output itself, not a detached copy, so the Q loss
    /// trains it too (`DdqnConfig::finetune_encoder`, once the encoder is pre-trained).
    #[module(skip)]
    q_trains_encoder: bool,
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

/// Widths of the convolutions, one per stride: `base·2^i`, capped at `max`.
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
        let freeze_encoder = config.freeze_encoder && kind.has_image();
        let (image_branch, state_branch, trunk_in) = match kind {
            NetKind::State => (None, None, state_dim),
            // A frozen image encoder ends in a block of its own, so that the Q path after it
            // has every hidden layer, as deep as the state network.
            NetKind::Image if freeze_encoder => (
                Some(fc_block(rng, features, config.branch_width, norm, device)),
                None,
                config.branch_width,
            ),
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
        // A frozen encoder's output (the image branch) is what the auxiliary head reads.
        let aux_in = if freeze_encoder {
            config.branch_width
        } else {
            width
        };
        let aux_head = (kind.has_image() && config.aux_weight > 0.0)
            .then(|| linear(rng, aux_in, state_dim, device));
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
            freeze_encoder,
            q_trains_encoder: false,
        })
    }

    pub fn kind(&self) -> NetKind {
        self.kind
    }

    /// The network with its frozen encoder trained by the Q loss as well (`on`), as a
    /// fine-tuned pre-trained encoder is (`DdqnConfig::finetune_encoder`); nothing changes
    /// in a network without a frozen encoder, whose Q loss trains the CNN anyway.
    pub fn with_q_training_encoder(mut self, on: bool) -> Self {
        self.q_trains_encoder = on;
        self
    }

    /// Stride of the first convolution (what `frames_to_patches` needs).
    pub fn first_stride(&self) -> usize {
        self.first_stride
    }

    /// Shape of the images the network reads (image kinds).
    pub fn image_shape(&self) -> Option<ImageShape> {
        self.image
    }

    /// Input channels of the first convolution's weight (image kinds).
    pub fn first_conv_in_channels(&self) -> Option<usize> {
        self.convs.first().map(|b| b.conv.weight.dims()[1])
    }

    pub fn has_aux_head(&self) -> bool {
        self.aux_head.is_some()
    }

    /// Every float of the image encoder — the convolutions and, with a frozen encoder, the
    /// block the auxiliary head reads — in visit order; for tests and diagnostics.
    pub fn encoder_values(&self) -> Vec<f32> {
        let mut out: Vec<f32> = self
            .convs
            .iter()
            .flat_map(super::ddqn::module_values)
            .collect();
        if self.freeze_encoder {
            let block = self.image_branch.as_ref();
            out.extend(block.map(super::ddqn::module_values).unwrap_or_default());
        }
        out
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
        let image_features = if self.kind.has_image() {
            Some(self.cnn_features(input.image, input.patches)?)
        } else {
            None
        };
        self.trunk(image_features, input.state)
    }

    fn missing(&self, what: &str) -> RlError {
        RlError::Observation(format!("a {:?} network needs {what} input", self.kind))
    }

    /// The CNN's output `[B, C·h·w]` (flattened in (c, y, x) order) of the first layer's
    /// patches, or else of the images `[B, C, H, W]`. It runs on NHWC rows `[B·h·w, C]`
    /// (see `ConvBlock`).
    fn cnn_features(
        &self,
        image: Option<Tensor<4>>,
        patches: Option<Tensor<2>>,
    ) -> Result<Tensor<2>, RlError> {
        let mut blocks = self.convs.iter();
        let (mut x, b, mut h, mut w) = match (patches, self.image, self.convs.first()) {
            (Some(p), Some(shape), Some(first)) => {
                let h = conv_out(shape.height_px, self.first_stride);
                let w = conv_out(shape.width_px, self.first_stride);
                let b = p.dims()[0] / (h * w).max(1);
                blocks.next();
                (first.forward_patches(p, [b, h, w]), b, h, w)
            }
            _ => {
                let image = image.ok_or_else(|| self.missing("an image"))?;
                let [b, c, h, w] = image.dims();
                (image.permute([0, 2, 3, 1]).reshape([b * h * w, c]), b, h, w)
            }
        };
        for block in blocks {
            (x, h, w) = block.forward_rows(x, b, h, w);
        }
        let [_, c] = x.dims();
        Ok(x.reshape([b, h * w, c])
            .swap_dims(1, 2)
            .reshape([b, c * h * w]))
    }

    /// `forward` with the CNN run by burn's `Conv2d` and norm modules on NCHW images: the
    /// reference the tests hold the NHWC formulation to.
    #[cfg(test)]
    fn forward_reference(
        &self,
        image: Tensor<4>,
        state: Option<Tensor<2>>,
    ) -> Result<(Tensor<2>, Option<Tensor<2>>), RlError> {
        let mut x = image;
        for block in &self.convs {
            x = block.forward_nchw(x);
        }
        self.trunk(Some(x.flatten::<2>(1, 3)), state)
    }

    /// Everything after the CNN: branches, hidden layers, heads.
    fn trunk(
        &self,
        image_features: Option<Tensor<2>>,
        state: Option<Tensor<2>>,
    ) -> Result<(Tensor<2>, Option<Tensor<2>>), RlError> {
        let missing = |what: &str| self.missing(what);
        if self.freeze_encoder {
            // The auxiliary prediction of the encoder's output, which the Q path then reads
            // detached (or, fine-tuned, as it is).
            let encoded = self.encoder_block(image_features.ok_or_else(|| missing("an image"))?)?;
            let aux = self.aux_head.as_ref().map(|h| h.forward(encoded.clone()));
            let q_in = if self.q_trains_encoder {
                encoded
            } else {
                encoded.detach()
            };
            return Ok((self.q_from_encoded(q_in, state)?, aux));
        }
        let mut x = match self.kind {
            NetKind::State => state.ok_or_else(|| missing("a state"))?,
            NetKind::Image => image_features.ok_or_else(|| missing("an image"))?,
            NetKind::Mixed => {
                let (Some(ib), Some(sb)) = (&self.image_branch, &self.state_branch) else {
                    return Err(missing("branch"));
                };
                let img = ib.forward(image_features.ok_or_else(|| missing("an image"))?);
                let st = sb.forward(state.ok_or_else(|| missing("a state"))?);
                Tensor::cat(vec![img, st], 1)
            }
        };
        for block in &self.hidden {
            x = block.forward(x);
        }
        let aux = self.aux_head.as_ref().map(|h| h.forward(x.clone()));
        Ok((self.q_head.forward(x), aux))
    }

    /// The block of a frozen encoder after the CNN: the image branch.
    fn encoder_block(&self, image_features: Tensor<2>) -> Result<Tensor<2>, RlError> {
        Ok(match &self.image_branch {
            Some(b) => b.forward(image_features),
            None => image_features,
        })
    }

    /// Width of a frozen encoder's output (`encode`), `None` without one
    /// (`NetConfig::freeze_encoder`).
    pub fn encoded_width(&self) -> Option<usize> {
        if !self.freeze_encoder {
            return None;
        }
        self.image_branch
            .as_ref()
            .map(|b| b.linear.weight.dims()[1])
    }

    /// A frozen encoder's output `[B, encoded_width]` for the images of `input` (what the
    /// auxiliary head reads and the Q path reads detached).
    pub fn encode(&self, input: NetInput) -> Result<Tensor<2>, RlError> {
        if !self.freeze_encoder {
            return Err(RlError::Config(
                "only a network with a frozen encoder has encoded features".into(),
            ));
        }
        let features = self.cnn_features(input.image, input.patches)?;
        self.encoder_block(features)
    }

    /// The auxiliary head's state prediction `[B, state_dim]` from a frozen encoder's output,
    /// computing nothing of the Q path (what pre-training trains).
    pub fn predict_state(&self, input: NetInput) -> Result<Tensor<2>, RlError> {
        let head = self.aux_head.as_ref().ok_or_else(|| {
            RlError::Config("only a network with an auxiliary head predicts the state".into())
        })?;
        Ok(head.forward(self.encode(input)?))
    }

    /// Q-values `[B, |A|]` of a frozen encoder's output (`encode`) and, in mixed mode, the
    /// state: everything of the network after the encoder.
    pub fn q_from_encoded(
        &self,
        encoded: Tensor<2>,
        state: Option<Tensor<2>>,
    ) -> Result<Tensor<2>, RlError> {
        let mut x = match self.kind {
            NetKind::Mixed => {
                let sb = self
                    .state_branch
                    .as_ref()
                    .ok_or_else(|| self.missing("branch"))?;
                let st = sb.forward(state.ok_or_else(|| self.missing("a state"))?);
                Tensor::cat(vec![encoded, st], 1)
            }
            _ => encoded,
        };
        for block in &self.hidden {
            x = block.forward(x);
        }
        Ok(self.q_head.forward(x))
    }

    /// This network with the frozen encoder (CNN and the block after it) and auxiliary head of
    /// `source`, a network of the same structure on any device.
    /// A copy for a second thread's pass of the auxiliary loss (`encoder::pretrain`): the
    /// encoder and the auxiliary head forked (the same parameters and ids, as leaves of a graph
    /// of their own: one backward pass consumes its whole graph), the rest without gradients,
    /// so that the pass leaves no unconsumed leaves in the autodiff graph for later steps to
    /// clean up.
    pub fn aux_twin(&self, device: &Device) -> QNet {
        let mut twin = self.clone();
        twin.convs = twin.convs.into_iter().map(|c| c.fork(device)).collect();
        twin.image_branch = twin.image_branch.map(|b| b.fork(device));
        twin.aux_head = twin.aux_head.map(|h| h.fork(device));
        twin.state_branch = twin.state_branch.map(Module::no_grad);
        twin.hidden = twin.hidden.into_iter().map(Module::no_grad).collect();
        twin.q_head = twin.q_head.no_grad();
        twin
    }

    pub fn with_encoder_of(mut self, source: &QNet) -> QNet {
        use super::ddqn::polyak_update;
        for (mine, theirs) in self.convs.iter_mut().zip(&source.convs) {
            *mine = polyak_update(mine.clone(), theirs, 1.0);
        }
        if let (Some(mine), Some(theirs)) = (self.image_branch.take(), &source.image_branch) {
            self.image_branch = Some(polyak_update(mine, theirs, 1.0));
        }
        if let (Some(mine), Some(theirs)) = (self.aux_head.take(), &source.aux_head) {
            self.aux_head = Some(polyak_update(mine, theirs, 1.0));
        }
        self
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
                        if f.has_shape(
                            s.width_px as u32,
                            s.height_px as u32,
                            s.channels as u32,
                        ) =>
                    {
                        slices.push(f.pixels.as_slice())
                    }
                    Some(f) => {
                        return Err(RlError::Observation(format!(
                            "frame {}×{} px of {} channels, the network reads {}×{} of {}",
                            f.width_px,
                            f.height_px,
                            f.channels,
                            s.width_px,
                            s.height_px,
                            s.channels
                        )));
                    }
                    None => {
                        return Err(RlError::Observation(
                            "observation has no image; the network reads images".into(),
                        ));
                    }
                }
            }
            let rows = frames_to_patches(
                &slices,
                s.channels,
                s.height_px,
                s.width_px,
                first_stride,
                scratch,
            );
            Some(Tensor::from_data(
                TensorData::new(scratch.clone(), [rows, 9 * s.channels]),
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

/// Writes the 3×3, padding-1 patches of `frames` (rows of `channels` interleaved `u8`
/// channels, HWC) seen by a first convolution of `stride`, as rows `[B·H₁·W₁, 9·C]` in [0, 1]
/// with columns in the order (channel, ky, kx) of a `[c_out, C, 3, 3]` convolution weight;
/// returns the row count.
pub fn frames_to_patches(
    frames: &[&[u8]],
    channels: usize,
    height_px: usize,
    width_px: usize,
    stride: usize,
    out: &mut Vec<f32>,
) -> usize {
    let c = channels.max(1);
    let cols = 9 * c;
    let stride = stride.max(1);
    let ho = (height_px.max(1) - 1) / stride + 1;
    let wo = (width_px.max(1) - 1) / stride + 1;
    let rows = frames.len() * ho * wo;
    out.clear();
    out.resize(rows * cols, 0.0);
    let mut row = 0;
    for frame in frames {
        for oy in 0..ho {
            for ox in 0..wo {
                let dst = &mut out[row * cols..(row + 1) * cols];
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
                        let src = (y as usize * width_px + x as usize) * c;
                        if let Some(px) = frame.get(src..src + c) {
                            let k = ky * 3 + kx;
                            for (ch, &v) in px.iter().enumerate() {
                                dst[9 * ch + k] = f32::from(v) / 255.0;
                            }
                        }
                    }
                }
                row += 1;
            }
        }
    }
    rows
}

/// Writes `frames` (rows of `channels` interleaved `u8` channels, HWC) as one `[B, C, H, W]`
/// block of `f32` in [0, 1].
pub fn frames_to_chw(
    frames: &[&[u8]],
    channels: usize,
    height_px: usize,
    width_px: usize,
    out: &mut Vec<f32>,
) {
    let c = channels.max(1);
    let plane = height_px * width_px;
    out.clear();
    out.resize(frames.len() * c * plane, 0.0);
    for (b, frame) in frames.iter().enumerate() {
        let base = b * c * plane;
        let block = &mut out[base..base + c * plane];
        for (p, px) in frame.chunks_exact(c).take(plane).enumerate() {
            for (ch, &v) in px.iter().enumerate() {
                block[ch * plane + p] = f32::from(v) / 255.0;
            }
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
        // A shallower trunk: one width per stride.
        let c = NetConfig::new()
            .with_cnn_strides(vec![2, 2, 2])
            .with_cnn_base_width(16);
        assert_eq!(cnn_widths(&c), vec![16, 32, 32]);
        assert_eq!(cnn_output_side(64, &c.cnn_strides), 8);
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
        for (stride, channels) in [(1, 3), (2, 3), (2, 4), (1, 6)] {
            let mut c = NetConfig::new();
            c.cnn_strides[0] = stride;
            let shape = ImageShape {
                channels,
                height_px: 18,
                width_px: 14,
            };
            let net =
                QNet::new(NetKind::Image, &c, 6, 5, Some(shape), &mut rng, &device).expect("net");
            assert_eq!(net.first_conv_in_channels(), Some(channels));
            let frames: Vec<Vec<u8>> = (0..3)
                .map(|_| (0..18 * 14 * channels).map(|_| rng.random()).collect())
                .collect();
            let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
            let mut chw = Vec::new();
            frames_to_chw(&refs, channels, 18, 14, &mut chw);
            let mut patches = Vec::new();
            let rows = frames_to_patches(&refs, channels, 18, 14, stride, &mut patches);
            let image = Tensor::from_data(TensorData::new(chw, [3, channels, 18, 14]), &device);
            let patches =
                Tensor::from_data(TensorData::new(patches, [rows, 9 * channels]), &device);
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
                assert!(
                    (x - y).abs() < 1e-4,
                    "stride {stride}, {channels} channels: {x} vs {y}"
                );
            }
        }
    }

    fn random_tensor<const D: usize>(
        rng: &mut ChaCha8Rng,
        dims: [usize; D],
        low: f32,
        device: &Device,
    ) -> Tensor<D> {
        let n = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(low..1.0)).collect();
        Tensor::from_data(TensorData::new(v, dims), device)
    }

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().expect("f32 values")
    }

    /// Equal within 1e-4, relative for values above 1 (gradients sum many terms).
    fn assert_close(what: &str, a: Option<Vec<f32>>, b: Option<Vec<f32>>) {
        let (a, b) = (a.expect(what), b.expect(what));
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-4 * x.abs().max(1.0),
                "{what}[{i}]: {x} vs {y}"
            );
        }
    }

    #[test]
    fn conv_blocks_equal_burns_conv2d_and_norms_forward_and_backward() {
        let device = crate::rl::backend::train_device();
        let shapes = [
            (3, 8, 2, 18, 14),
            (8, 16, 2, 9, 7),
            (16, 32, 1, 8, 8),
            (32, 32, 2, 5, 5),
            (32, 32, 1, 4, 4),
            (6, 4, 1, 7, 9),
            (4, 5, 2, 1, 3),
        ];
        for (k, &(c_in, c_out, stride, h, w)) in shapes.iter().enumerate() {
            for norm in [NormKind::Batch, NormKind::Layer, NormKind::None] {
                let make = || {
                    let mut rng = ChaCha8Rng::seed_from_u64(k as u64);
                    conv_block(&mut rng, c_in, c_out, stride, norm, &device)
                };
                // Two equal blocks, so that each path moves its own running statistics.
                let (reference, block) = (make(), make());
                let mut rng = ChaCha8Rng::seed_from_u64(100 + k as u64);
                let b = 3;
                let (ho, wo) = (conv_out(h, stride), conv_out(w, stride));
                let x = random_tensor(&mut rng, [b, c_in, h, w], -1.0, &device);
                let mix = random_tensor(&mut rng, [b, c_out, ho, wo], -1.0, &device);
                let what = format!("{c_in}→{c_out} stride {stride} {h}×{w} {norm:?}");
                // Training forward (batch statistics) and backward of a random mix of outputs.
                let xa = x.clone().require_grad();
                let ya = reference.forward_nchw(xa.clone());
                let ga = ya.clone().mul(mix.clone()).sum().backward();
                let xb = x.clone().require_grad();
                let rows = xb.clone().permute([0, 2, 3, 1]).reshape([b * h * w, c_in]);
                let (yb, h2, w2) = block.forward_rows(rows, b, h, w);
                assert_eq!((h2, w2), (ho, wo), "{what}");
                let yb = yb.reshape([b, ho, wo, c_out]).permute([0, 3, 1, 2]);
                let gb = yb.clone().mul(mix).sum().backward();
                let tag = |t: &str| format!("{what}: {t}");
                assert_close(&tag("output"), Some(values(ya)), Some(values(yb)));
                assert_close(
                    &tag("input gradient"),
                    xa.grad(&ga).map(values),
                    xb.grad(&gb).map(values),
                );
                assert_close(
                    &tag("weight gradient"),
                    reference.conv.weight.grad(&ga).map(values),
                    block.conv.weight.grad(&gb).map(values),
                );
                let bias = |c: &ConvBlock, g| c.conv.bias.as_ref().and_then(|p| p.grad(g));
                assert_close(
                    &tag("bias gradient"),
                    bias(&reference, &ga).map(values),
                    bias(&block, &gb).map(values),
                );
                if let (Some(na), Some(nb)) = (&reference.bn, &block.bn) {
                    for (t, a, b) in [
                        ("gamma gradient", na.gamma.grad(&ga), nb.gamma.grad(&gb)),
                        ("beta gradient", na.beta.grad(&ga), nb.beta.grad(&gb)),
                        (
                            "running mean",
                            Some(na.running_mean.value()),
                            Some(nb.running_mean.value()),
                        ),
                        (
                            "running variance",
                            Some(na.running_var.value()),
                            Some(nb.running_var.value()),
                        ),
                    ] {
                        assert_close(&tag(t), a.map(values), b.map(values));
                    }
                }
                if let (Some(na), Some(nb)) = (&reference.gn, &block.gn) {
                    let g = |n: &GroupNorm, grads| n.gamma.as_ref().and_then(|p| p.grad(grads));
                    let be = |n: &GroupNorm, grads| n.beta.as_ref().and_then(|p| p.grad(grads));
                    assert_close(
                        &tag("gamma gradient"),
                        g(na, &ga).map(values),
                        g(nb, &gb).map(values),
                    );
                    assert_close(
                        &tag("beta gradient"),
                        be(na, &ga).map(values),
                        be(nb, &gb).map(values),
                    );
                }
                // Inference forward (running statistics, moved by the training forward above).
                let (va, vb) = (reference.valid(), block.valid());
                let xi = x.inner();
                let ya = va.forward_nchw(xi.clone());
                let rows = xi.permute([0, 2, 3, 1]).reshape([b * h * w, c_in]);
                let yb = vb.forward_rows(rows, b, h, w).0;
                let yb = yb.reshape([b, ho, wo, c_out]).permute([0, 3, 1, 2]);
                assert_close(&tag("inference output"), Some(values(ya)), Some(values(yb)));
            }
        }
    }

    /// Largest difference of `b` from `a`, relative to max(1, |a|).
    fn max_rel_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs() / x.abs().max(1.0))
            .fold(0.0, f32::max)
    }

    #[test]
    fn networks_equal_their_conv2d_reference() {
        // Whole networks in training mode: BatchNorm's batch statistics over few rows (the last
        // layers see 1×1 or 2×2 maps) make Q and the gradients ill-conditioned: float rounding
        // of either formulation moves them by more than 1e-4 (burn's BatchNorm is itself the
        // less accurate of the two, see `batch_norm_rows_is_as_accurate_as_burns`). The bound
        // there is what the reference moves by when each input value is scaled by 1 ± 1e-5 (at
        // least 1e-4); without BatchNorm, blocks alone and inference forwards are held to 1e-4.
        let train = crate::rl::backend::train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for (kind, norm, px, channels, b) in [
            (NetKind::Image, NormKind::Batch, 16, 3, 8),
            (NetKind::Image, NormKind::Batch, 32, 3, 16),
            (NetKind::Mixed, NormKind::Batch, 20, 4, 8),
            (NetKind::Image, NormKind::Layer, 16, 3, 8),
            (NetKind::Image, NormKind::None, 18, 6, 8),
        ] {
            let mut c = NetConfig::new();
            c.norm = norm;
            // Gradients of Q reach the convolutions only through an encoder that is not frozen.
            c.freeze_encoder = false;
            let shape = ImageShape {
                channels,
                height_px: px,
                width_px: px,
            };
            let net = QNet::new(kind, &c, 6, 5, Some(shape), &mut rng, &train).expect("net");
            let image = random_tensor(&mut rng, [b, channels, px, px], 0.0, &train);
            let state = random_tensor(&mut rng, [b, 6], -1.0, &train);
            let mix = random_tensor(&mut rng, [b, 5], -1.0, &train);
            let what = format!("{kind:?} {norm:?} {px} px batch {b}");
            // Q, aux and every conv weight's gradient of a random mix of the Q-values.
            let run = |out: Result<(Tensor<2>, Option<Tensor<2>>), RlError>| {
                let (q, aux) = out.expect("forward");
                let grads = q.clone().mul(mix.clone()).sum().backward();
                let mut v = vec![values(q), aux.map(values).unwrap_or_default()];
                for block in &net.convs {
                    v.push(block.conv.weight.grad(&grads).map(values).expect("grad"));
                }
                v
            };
            let reference = run(net.forward_reference(image.clone(), Some(state.clone())));
            let noise = random_tensor(&mut rng, [b, channels, px, px], -1.0, &train);
            let nudged_image = image.clone().mul(noise.mul_scalar(1e-5).add_scalar(1.0));
            let nudged = run(net.forward_reference(nudged_image, Some(state.clone())));
            let ours = run(net.forward(NetInput {
                state: Some(state.clone()),
                image: Some(image.clone()),
                patches: None,
            }));
            for (i, ((a, n), o)) in reference.iter().zip(&nudged).zip(&ours).enumerate() {
                let part = match i {
                    0 => "Q".to_string(),
                    1 => "aux".to_string(),
                    _ => format!("conv {} weight gradient", i - 2),
                };
                let bound = max_rel_diff(a, n).max(1e-4);
                let diff = max_rel_diff(a, o);
                assert!(
                    diff <= bound,
                    "{what}: {part} differs by {diff:.2e}, the reference moves by {bound:.2e}"
                );
            }
            let valid = net.valid();
            let (qa, aux_a) = valid
                .forward_reference(image.clone().inner(), Some(state.clone().inner()))
                .expect("reference");
            let (qb, aux_b) = valid
                .forward(NetInput {
                    state: Some(state.inner()),
                    image: Some(image.inner()),
                    patches: None,
                })
                .expect("forward");
            assert_close(
                &format!("{what}: inference Q"),
                Some(values(qa)),
                Some(values(qb)),
            );
            assert_close(
                &format!("{what}: inference aux"),
                aux_a.map(values),
                aux_b.map(values),
            );
        }
    }

    #[test]
    fn batch_norm_rows_is_as_accurate_as_burns() {
        // Columns with |mean| ≫ σ, where a mean summed directly loses digits that normalising
        // by σ then amplifies, and (spread 0) post-ReLU columns that are mostly zero (the
        // share of zeros growing with the column index up to 99.9 %); the truth in f64.
        let device = crate::rl::backend::train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (shape, c, spread) in [
            ([4, 32, 32], 16, 0.01),
            ([32, 32, 32], 8, 0.01),
            ([32, 4, 4], 32, 0.01),
            ([16, 16, 16], 4, 1.0),
            ([32, 32, 32], 8, 0.0),
        ] {
            let n = shape.iter().product::<usize>();
            let v: Vec<f32> = (0..n * c)
                .map(|i| {
                    let j = (i % c) as f64;
                    let u: f64 = rng.random_range(-1.0..1.0);
                    if spread == 0.0 {
                        let zeros = 1.0 - 0.5 * 0.002f64.powf(j / (c - 1) as f64);
                        (u - (2.0 * zeros - 1.0)).max(0.0) as f32
                    } else {
                        (3.0 + j + spread * u) as f32
                    }
                })
                .collect();
            let mut truth = vec![0.0f64; n * c];
            for j in 0..c {
                let col: Vec<f64> = (0..n).map(|i| f64::from(v[i * c + j])).collect();
                let mean = col.iter().sum::<f64>() / n as f64;
                let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
                for (i, x) in col.iter().enumerate() {
                    truth[i * c + j] = (x - mean) / (var + 1e-5).sqrt();
                }
            }
            let error = |out: Tensor<2>| {
                values(out)
                    .iter()
                    .zip(&truth)
                    .map(|(x, t)| (f64::from(*x) - t).abs())
                    .fold(0.0, f64::max)
            };
            let bn = BatchNormConfig::new(c).init(&device);
            let x = Tensor::<2>::from_data(TensorData::new(v, [n, c]), &device);
            let burn = error(bn.forward(x.clone()));
            let ours = error(batch_norm_rows(&bn, x, shape));
            assert!(
                ours <= burn.max(1e-6),
                "{shape:?}×{c}, spread {spread}: error {ours:.2e}, burn's {burn:.2e}"
            );
        }
    }

    #[test]
    fn a_training_step_is_identical_whatever_the_thread_count() {
        let step = || {
            let device = crate::rl::backend::train_device();
            let mut rng = ChaCha8Rng::seed_from_u64(12);
            let shape = ImageShape {
                channels: 3,
                height_px: 64,
                width_px: 64,
            };
            let mut c = NetConfig::new();
            // Gradients of Q reach the convolutions only through an encoder that is not frozen.
            c.freeze_encoder = false;
            let net =
                QNet::new(NetKind::Image, &c, 6, 5, Some(shape), &mut rng, &device).expect("net");
            let b = 32;
            let frames: Vec<Vec<u8>> = (0..b)
                .map(|_| (0..64 * 64 * 3).map(|_| rng.random()).collect())
                .collect();
            let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
            let mut patches = Vec::new();
            let rows = frames_to_patches(&refs, 3, 64, 64, c.cnn_strides[0], &mut patches);
            let patches = Tensor::from_data(TensorData::new(patches, [rows, 27]), &device);
            let (q, _) = net
                .forward(NetInput {
                    state: None,
                    image: None,
                    patches: Some(patches),
                })
                .expect("forward");
            let grads = q.clone().mul_scalar(0.5).sum().backward();
            let mut out = values(q);
            for block in &net.convs {
                out.extend(block.conv.weight.grad(&grads).map(values).expect("grad"));
            }
            out
        };
        let runs: Vec<Vec<f32>> = [1, 2, 3]
            .into_iter()
            .map(|threads| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .expect("pool")
                    .install(step)
            })
            .collect();
        assert_eq!(runs[0], runs[1], "1 vs 2 threads");
        assert_eq!(runs[0], runs[2], "1 vs 3 threads");
    }

    #[test]
    fn im2col_rows_read_the_zero_row_outside_the_image() {
        // One 2×3 image, stride 2: outputs (0, 0) and (0, 1); the zero row is index 6.
        let idx = im2col_rows(1, 2, 3, 2);
        assert_eq!(idx.len(), 2 * 9);
        assert_eq!(&idx[..9], &[6, 6, 6, 6, 0, 1, 6, 3, 4]);
        assert_eq!(&idx[9..], &[6, 6, 6, 1, 2, 6, 4, 5, 6]);
    }

    #[test]
    fn frames_become_planar_unit_floats() {
        let frame: Vec<u8> = vec![255, 0, 51, 0, 255, 102];
        let mut out = Vec::new();
        frames_to_chw(&[&frame], 3, 1, 2, &mut out);
        assert_eq!(out, vec![1.0, 0.0, 0.0, 1.0, 0.2, 0.4]);
        // Two pixels of mono + depth: planes r, g, b, depth.
        let frame: Vec<u8> = vec![255, 0, 51, 102, 0, 255, 102, 51];
        frames_to_chw(&[&frame], 4, 1, 2, &mut out);
        assert_eq!(out, vec![1.0, 0.0, 0.0, 1.0, 0.2, 0.4, 0.4, 0.2]);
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
