//! An independent EffLoc in candle: EfficientViT-MSRA + the pose regressor, read
//! from the safetensors the export writes under timm's parameter names.
//!
//! Written from the architecture (timm's `efficientvit_msra.py` and the paper), not
//! from the ONNX graph, so that a broken export, a wrong output layout or a wrong
//! preprocessing in the served path shows up as a difference. The structure (widths,
//! depths, heads, key/value dims, q kernels, window sizes) is read off the tensors'
//! names and shapes; the input size comes from the file's metadata.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, IndexOp, Result, Tensor, D};

/// BatchNorm's epsilon in PyTorch's default.
const BN_EPS: f64 = 1e-5;

/// How the attention biases are indexed: `Correct` is timm's |dy| * res + |dx|;
/// `Transposed` (|dx| * res + |dy|) is a deliberate bug for the mutation test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BiasIndexing {
    Correct,
    Transposed,
}

pub struct EffLocReference {
    tensors: HashMap<String, Tensor>,
    pub input_size: usize,
    pub metadata: HashMap<String, String>,
    bias_indexing: BiasIndexing,
}

impl EffLocReference {
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_with(path, BiasIndexing::Correct)
    }

    pub fn load_with(path: &Path, bias_indexing: BiasIndexing) -> Result<Self> {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)?;
        let bytes = std::fs::read(path)?;
        let (_, st_meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(candle_core::Error::wrap)?;
        let metadata: HashMap<String, String> = st_meta.metadata().clone().unwrap_or_default().into_iter().collect();
        let input_size = metadata.get("effloc.input_size").and_then(|s| s.parse().ok()).unwrap_or(256);
        Ok(EffLocReference { tensors, input_size, metadata, bias_indexing })
    }

    fn t(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).ok_or_else(|| candle_core::Error::Msg(format!("missing tensor {name}")))
    }

    fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// Images [N, 3, S, S] (normalised) -> raw output [N, 6].
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let mut x = self.patch_embed(images)?;
        let mut resolution = self.input_size / 16;
        for stage in 0.. {
            let prefix = format!("stages.{stage}");
            if !self.has(&format!("{prefix}.blocks.0.dw0.m.conv.weight")) {
                break;
            }
            if self.has(&format!("{prefix}.downsample.patchmerge.conv1.conv.weight")) {
                x = self.downsample(&x, &format!("{prefix}.downsample"))?;
                resolution = (resolution - 1) / 2 + 1;
            }
            for block in 0.. {
                let p = format!("{prefix}.blocks.{block}");
                if !self.has(&format!("{p}.dw0.m.conv.weight")) {
                    break;
                }
                x = self.block(&x, &p, resolution)?;
            }
        }
        let pooled = x.mean(D::Minus1)?.mean(D::Minus1)?; // global average pool -> [N, C]
        self.regressor(&pooled)
    }

    // --- layers -------------------------------------------------------------------

    /// Conv2d (no bias) + BatchNorm in inference form.
    fn conv_norm(&self, x: &Tensor, p: &str, stride: usize, groups: usize) -> Result<Tensor> {
        let w = self.t(&format!("{p}.conv.weight"))?;
        let k = w.dim(3)?;
        let y = x.conv2d(w, k / 2, stride, 1, groups)?;
        self.batch_norm(&y, &format!("{p}.bn"))
    }

    fn batch_norm(&self, x: &Tensor, p: &str) -> Result<Tensor> {
        let gamma = self.t(&format!("{p}.weight"))?;
        let beta = self.t(&format!("{p}.bias"))?;
        let mean = self.t(&format!("{p}.running_mean"))?;
        let var = self.t(&format!("{p}.running_var"))?;
        let scale = gamma.div(&var.affine(1.0, BN_EPS)?.sqrt()?)?;
        let shift = beta.sub(&mean.mul(&scale)?)?;
        let c = scale.dim(0)?;
        x.broadcast_mul(&scale.reshape((1, c, 1, 1))?)?.broadcast_add(&shift.reshape((1, c, 1, 1))?)
    }

    fn depthwise(&self, x: &Tensor, p: &str, stride: usize) -> Result<Tensor> {
        let channels = x.dim(1)?;
        self.conv_norm(x, p, stride, channels)
    }

    /// 1x1 conv -> ReLU -> 1x1 conv, each with BN.
    fn conv_mlp(&self, x: &Tensor, p: &str) -> Result<Tensor> {
        let h = self.conv_norm(x, &format!("{p}.pw1"), 1, 1)?.relu()?;
        self.conv_norm(&h, &format!("{p}.pw2"), 1, 1)
    }

    fn patch_embed(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for i in 1..=4 {
            x = self.conv_norm(&x, &format!("patch_embed.conv{i}"), 2, 1)?;
            if i < 4 {
                x = x.relu()?;
            }
        }
        Ok(x)
    }

    fn downsample(&self, x: &Tensor, p: &str) -> Result<Tensor> {
        let x = self.residual_dw_ffn(x, &format!("{p}.res1"))?;
        let pm = format!("{p}.patchmerge");
        let h = self.conv_norm(&x, &format!("{pm}.conv1"), 1, 1)?.relu()?;
        let h = self.depthwise(&h, &format!("{pm}.conv2"), 2)?.relu()?;
        let h = self.squeeze_excite(&h, &format!("{pm}.se"))?;
        let x = self.conv_norm(&h, &format!("{pm}.conv3"), 1, 1)?;
        self.residual_dw_ffn(&x, &format!("{p}.res2"))
    }

    /// x + dw3x3(x), then x + ffn(x): the downsample's res1 / res2 pairs.
    fn residual_dw_ffn(&self, x: &Tensor, p: &str) -> Result<Tensor> {
        let x = (x + self.depthwise(x, &format!("{p}.0.m"), 1)?)?;
        &x + self.conv_mlp(&x, &format!("{p}.1.m"))?
    }

    fn squeeze_excite(&self, x: &Tensor, p: &str) -> Result<Tensor> {
        let s = x.mean_keepdim(D::Minus1)?.mean_keepdim(D::Minus2)?;
        let s = s.conv2d(self.t(&format!("{p}.fc1.weight"))?, 0, 1, 1, 1)?;
        let s = s.broadcast_add(&self.t(&format!("{p}.fc1.bias"))?.reshape((1, (), 1, 1))?)?.relu()?;
        let s = s.conv2d(self.t(&format!("{p}.fc2.weight"))?, 0, 1, 1, 1)?;
        let s = s.broadcast_add(&self.t(&format!("{p}.fc2.bias"))?.reshape((1, (), 1, 1))?)?;
        x.broadcast_mul(&candle_nn::ops::sigmoid(&s)?)
    }

    /// dw0 -> ffn0 -> mixer (window attention) -> dw1 -> ffn1, each residual.
    fn block(&self, x: &Tensor, p: &str, resolution: usize) -> Result<Tensor> {
        let x = (x + self.depthwise(x, &format!("{p}.dw0.m"), 1)?)?;
        let x = (&x + self.conv_mlp(&x, &format!("{p}.ffn0.m"))?)?;
        let x = (&x + self.window_attention(&x, &format!("{p}.mixer.m.attn"), resolution)?)?;
        let x = (&x + self.depthwise(&x, &format!("{p}.dw1.m"), 1)?)?;
        &x + self.conv_mlp(&x, &format!("{p}.ffn1.m"))?
    }

    /// LocalWindowAttention: zero-pad bottom/right to a multiple of the window,
    /// attend per window, crop back.
    fn window_attention(&self, x: &Tensor, p: &str, resolution: usize) -> Result<Tensor> {
        let offsets = self.t(&format!("{p}.attention_biases"))?.dim(1)?;
        let ws = (offsets as f64).sqrt().round() as usize;
        assert_eq!(ws * ws, offsets, "attention_biases must cover a square window");
        // timm shrinks the window to the stage's resolution when that is smaller.
        assert!(ws <= resolution, "window {ws} larger than the stage resolution {resolution}");
        let (b, c, h, w) = x.dims4()?;
        if h == ws && w == ws {
            return self.cascaded_group_attention(x, p, ws);
        }
        let pad_b = (ws - h % ws) % ws;
        let pad_r = (ws - w % ws) % ws;
        let (ph, pw) = (h + pad_b, w + pad_r);
        let (nh, nw) = (ph / ws, pw / ws);
        let xs = x.permute((0, 2, 3, 1))?.pad_with_zeros(1, 0, pad_b)?.pad_with_zeros(2, 0, pad_r)?;
        let xs = xs
            .reshape((b, nh, ws, nw, ws, c))?
            .transpose(2, 3)?
            .contiguous()?
            .reshape((b * nh * nw, ws, ws, c))?
            .permute((0, 3, 1, 2))?
            .contiguous()?;
        let ys = self.cascaded_group_attention(&xs, p, ws)?;
        let ys = ys
            .permute((0, 2, 3, 1))?
            .contiguous()?
            .reshape((b, nh, nw, ws, ws, c))?
            .transpose(2, 3)?
            .contiguous()?
            .reshape((b, ph, pw, c))?;
        ys.narrow(1, 0, h)?.narrow(2, 0, w)?.permute((0, 3, 1, 2))?.contiguous()
    }

    /// Cascaded (sequential) group attention, eq. (5): head i sees its own channel
    /// chunk plus head i-1's output.
    fn cascaded_group_attention(&self, x: &Tensor, p: &str, ws: usize) -> Result<Tensor> {
        let biases = self.t(&format!("{p}.attention_biases"))?;
        let heads = biases.dim(0)?;
        let (b, _, h, w) = x.dims4()?;
        let n = h * w;
        let index = self.bias_index(ws)?;
        let chunks = x.chunk(heads, 1)?;
        let mut outputs = Vec::with_capacity(heads);
        let mut feat = chunks[0].clone();
        for (i, chunk) in chunks.iter().enumerate() {
            if i > 0 {
                feat = (&feat + chunk)?;
            }
            let dw = self.t(&format!("{p}.dws.{i}.conv.weight"))?;
            let key_dim = dw.dim(0)?;
            let qkv = self.conv_norm(&feat, &format!("{p}.qkvs.{i}"), 1, 1)?;
            let val_dim = qkv.dim(1)? - 2 * key_dim;
            let q = qkv.narrow(1, 0, key_dim)?;
            let k = qkv.narrow(1, key_dim, key_dim)?;
            let v = qkv.narrow(1, 2 * key_dim, val_dim)?;
            let q = self.depthwise(&q.contiguous()?, &format!("{p}.dws.{i}"), 1)?;
            let q = q.reshape((b, key_dim, n))?.affine((key_dim as f64).powf(-0.5), 0.0)?;
            let k = k.contiguous()?.reshape((b, key_dim, n))?;
            let v = v.contiguous()?.reshape((b, val_dim, n))?;
            let bias = biases.i(i)?.index_select(&index, 0)?.reshape((n, n))?;
            let attn = q.transpose(1, 2)?.contiguous()?.matmul(&k)?.broadcast_add(&bias)?;
            let attn = candle_nn::ops::softmax_last_dim(&attn)?;
            feat = v.matmul(&attn.transpose(1, 2)?.contiguous()?)?.reshape((b, val_dim, h, w))?;
            outputs.push(feat.clone());
        }
        let cat = Tensor::cat(&outputs, 1)?.relu()?;
        self.conv_norm(&cat, &format!("{p}.proj.1"), 1, 1)
    }

    /// idx(p1, p2) over the window's points in row-major order.
    fn bias_index(&self, res: usize) -> Result<Tensor> {
        let mut idx = Vec::with_capacity(res.pow(4));
        for p1 in 0..res * res {
            for p2 in 0..res * res {
                let dy = (p1 / res).abs_diff(p2 / res);
                let dx = (p1 % res).abs_diff(p2 % res);
                idx.push(match self.bias_indexing {
                    BiasIndexing::Correct => (dy * res + dx) as u32,
                    BiasIndexing::Transposed => (dx * res + dy) as u32,
                });
            }
        }
        Tensor::from_vec(idx, res.pow(4), &Device::Cpu)
    }

    /// fc -> ReLU -> (dropout: training only) -> [fc_xyz, fc_wpqr].
    fn regressor(&self, pooled: &Tensor) -> Result<Tensor> {
        let linear = |x: &Tensor, name: &str| -> Result<Tensor> {
            let w = self.t(&format!("pose.{name}.weight"))?;
            let b = self.t(&format!("pose.{name}.bias"))?;
            x.matmul(&w.t()?)?.broadcast_add(b)
        };
        let hidden = linear(pooled, "fc")?.relu()?;
        Tensor::cat(&[linear(&hidden, "fc_xyz")?, linear(&hidden, "fc_wpqr")?], 1)
    }
}

/// A batch tensor from preprocessed image slots.
pub fn batch(slots: &[Vec<f32>], size: usize) -> Result<Tensor> {
    let data: Vec<f32> = slots.iter().flatten().copied().collect();
    Tensor::from_vec(data, (slots.len(), 3, size, size), &Device::Cpu)
}

pub fn to_rows(t: &Tensor) -> Result<Vec<[f32; 6]>> {
    let rows = t.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    Ok(rows.into_iter().map(|r| std::array::from_fn(|i| r[i])).collect())
}
