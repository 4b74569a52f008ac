//! The burn side of the network, used for training: the same architecture as
//! [`crate::net`] (dense branch per input, concatenated, LSTM, dense output),
//! with the LSTM written out as one fused input projection and one fused
//! recurrent product per step, so its weights map one to one onto the f32
//! inference path.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor, TensorData};

use rand::Rng;

use crate::net::{LstmWeights, NetShape, NetWeights};

/// Uniform in +-1/sqrt(fan_in): burn's `KaimingUniform { gain: 1/sqrt(3) }`,
/// the default of `LinearConfig`.
fn uniform(rng: &mut impl Rng, fan_in: usize, n: usize) -> Vec<f32> {
    let bound = 1.0 / (fan_in as f32).sqrt();
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

fn initial_weights(shape: NetShape, rng: &mut impl Rng) -> NetWeights {
    let (f, g, d, h) = (
        shape.features(),
        4 * shape.hidden,
        shape.dense,
        shape.hidden,
    );
    let mut branch_w = Vec::with_capacity(shape.inputs() * d);
    let mut branch_b = Vec::with_capacity(shape.inputs() * d);
    for _ in 0..shape.inputs() {
        branch_w.extend(uniform(rng, 1, d));
        branch_b.extend(uniform(rng, 1, d));
    }
    let lstm = (0..shape.directions())
        .map(|_| {
            let wx = uniform(rng, f, f * g);
            let wh = uniform(rng, h, h * g);
            // Forget-gate bias 1: the usual start that lets state persist.
            let mut b = vec![0.0f32; g];
            b[h..2 * h].fill(1.0);
            LstmWeights { wx, wh, b }
        })
        .collect();
    let fan_out = h * shape.directions();
    let out_w = uniform(rng, fan_out, fan_out);
    let out_b = uniform(rng, fan_out, 1)[0];
    // Drawn after the ungated net's weights, so an ungated model's start is
    // what it was before the gate existed.
    let (gate_w, gate_b) = if shape.gated {
        (uniform(rng, fan_out, fan_out), uniform(rng, fan_out, 1)[0])
    } else {
        (Vec::new(), 0.0)
    };
    NetWeights {
        shape,
        branch_w,
        branch_b,
        lstm,
        out_w,
        out_b,
        gate_w,
        gate_b,
    }
}

#[derive(Module, Debug)]
pub struct LstmCellModule {
    /// features -> 4H, with the (single) bias.
    pub wx: Linear,
    /// H -> 4H, no bias.
    pub wh: Linear,
}

#[derive(Module, Debug)]
pub struct SurrogateNet {
    /// One Linear(1, dense) per input.
    pub branches: Vec<Linear>,
    /// Forward direction first; a second one runs in reverse over the window.
    pub lstm: Vec<LstmCellModule>,
    pub out: Linear,
    /// The move gate's logit head (gated shapes only).
    pub gate: Option<Linear>,
}

fn tensor_to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 tensor data")
}

impl SurrogateNet {
    /// Fresh weights drawn from `rng`, burn's default for `Linear` (uniform in
    /// +-1/sqrt(fan_in), weights and biases alike), forget-gate bias 1.
    ///
    /// Drawn here rather than by `LinearConfig::init` because burn's backends
    /// draw from one process-wide generator (`Backend::seed`): two trainings
    /// running at once (tests, a worker beside the embedded tune) interleave
    /// their draws and neither is reproducible for its seed.
    pub fn init(shape: &NetShape, device: &Device, rng: &mut impl Rng) -> SurrogateNet {
        Self::from_weights(&initial_weights(*shape, rng), device)
    }

    /// Builds the module from plain weights.
    pub fn from_weights(w: &NetWeights, device: &Device) -> SurrogateNet {
        let s = w.shape;
        let (f, g, d) = (s.features(), 4 * s.hidden, s.dense);
        let lin = |wv: Vec<f32>, din: usize, dout: usize, b: Option<Vec<f32>>| Linear {
            weight: Param::from_data(TensorData::new(wv, [din, dout]), device),
            bias: b.map(|b| Param::from_data(TensorData::new(b, [dout]), device)),
        };
        let branches = (0..s.inputs())
            .map(|k| {
                lin(
                    w.branch_w[k * d..(k + 1) * d].to_vec(),
                    1,
                    d,
                    Some(w.branch_b[k * d..(k + 1) * d].to_vec()),
                )
            })
            .collect();
        let lstm = w
            .lstm
            .iter()
            .map(|l| LstmCellModule {
                wx: lin(l.wx.clone(), f, g, Some(l.b.clone())),
                wh: lin(l.wh.clone(), s.hidden, g, None),
            })
            .collect();
        let out = lin(
            w.out_w.clone(),
            s.hidden * s.directions(),
            1,
            Some(vec![w.out_b]),
        );
        let gate = s.gated.then(|| {
            lin(
                w.gate_w.clone(),
                s.hidden * s.directions(),
                1,
                Some(vec![w.gate_b]),
            )
        });
        SurrogateNet {
            branches,
            lstm,
            out,
            gate,
        }
    }

    pub fn to_weights(&self, shape: NetShape) -> NetWeights {
        let mut branch_w = Vec::new();
        let mut branch_b = Vec::new();
        for b in &self.branches {
            branch_w.extend(tensor_to_vec(b.weight.val()));
            branch_b.extend(tensor_to_vec(b.bias.as_ref().expect("branch bias").val()));
        }
        let lstm = self
            .lstm
            .iter()
            .map(|l| LstmWeights {
                wx: tensor_to_vec(l.wx.weight.val()),
                wh: tensor_to_vec(l.wh.weight.val()),
                b: tensor_to_vec(l.wx.bias.as_ref().expect("lstm bias").val()),
            })
            .collect();
        let (gate_w, gate_b) = match &self.gate {
            Some(g) => (
                tensor_to_vec(g.weight.val()),
                tensor_to_vec(g.bias.as_ref().expect("gate bias").val())[0],
            ),
            None => (Vec::new(), 0.0),
        };
        NetWeights {
            shape,
            branch_w,
            branch_b,
            lstm,
            out_w: tensor_to_vec(self.out.weight.val()),
            out_b: tensor_to_vec(self.out.bias.as_ref().expect("out bias").val())[0],
            gate_w,
            gate_b,
        }
    }

    /// Branch features of a sequence: [B, T, N_INPUTS] -> [B, T, inputs *
    /// dense] (a net without the memory leaves the last column unread).
    fn features(&self, x: Tensor<3>) -> Tensor<3> {
        let parts = self
            .branches
            .iter()
            .enumerate()
            .map(|(k, lin)| lin.forward(x.clone().narrow(2, k, 1)).tanh())
            .collect();
        Tensor::cat(parts, 2)
    }

    fn cell(
        l: &LstmCellModule,
        zx: Tensor<2>,
        h: Tensor<2>,
        c: Tensor<2>,
        hidden: usize,
    ) -> (Tensor<2>, Tensor<2>) {
        // [B, 4H] -> four [B, H] gates in order i, f, g, o.
        let z = zx + l.wh.forward(h);
        let ig = sigmoid(z.clone().narrow(1, 0, hidden));
        let fg = sigmoid(z.clone().narrow(1, hidden, hidden));
        let gg = z.clone().narrow(1, 2 * hidden, hidden).tanh();
        let og = sigmoid(z.narrow(1, 3 * hidden, hidden));
        let c = fg * c + ig * gg;
        let h = og * c.clone().tanh();
        (h, c)
    }

    /// Stateful shape: [B, T, 4] and the state ([B, H] each) -> increments
    /// [B, T], the move gate's logits [B, T] (gated nets), and the state
    /// after the last step (for truncated BPTT across chunks).
    pub fn forward_seq(
        &self,
        x: Tensor<3>,
        state: (Tensor<2>, Tensor<2>),
        hidden: usize,
    ) -> (Tensor<2>, Option<Tensor<2>>, (Tensor<2>, Tensor<2>)) {
        let [b, t, _] = x.dims();
        let l = &self.lstm[0];
        let proj = l.wx.forward(self.features(x)); // [B, T, 4H]
        let (mut h, mut c) = state;
        let mut hs = Vec::with_capacity(t);
        for i in 0..t {
            let zx = proj.clone().narrow(1, i, 1).reshape([b, 4 * hidden]);
            (h, c) = Self::cell(l, zx, h, c, hidden);
            hs.push(h.clone());
        }
        let hs: Tensor<3> = Tensor::stack(hs, 1); // [B, T, H]
        let logits = self
            .gate
            .as_ref()
            .map(|g| g.forward(hs.clone()).reshape([b, t]));
        let y = self.out.forward(hs).reshape([b, t]);
        (y, logits, (h, c))
    }

    /// Windowed shape: [B, W, 4] -> the increment at the window's last step,
    /// [B], and the move gate's logit there (gated nets).
    pub fn forward_window(&self, x: Tensor<3>, hidden: usize) -> (Tensor<1>, Option<Tensor<1>>) {
        let [b, w, _] = x.dims();
        let feat = self.features(x);
        let device = feat.device();
        let mut finals = Vec::with_capacity(self.lstm.len());
        for (d, l) in self.lstm.iter().enumerate() {
            let proj = l.wx.forward(feat.clone()); // [B, W, 4H]
            let mut h = Tensor::<2>::zeros([b, hidden], &device);
            let mut c = Tensor::<2>::zeros([b, hidden], &device);
            for k in 0..w {
                let i = if d == 0 { k } else { w - 1 - k };
                let zx = proj.clone().narrow(1, i, 1).reshape([b, 4 * hidden]);
                (h, c) = Self::cell(l, zx, h, c, hidden);
            }
            finals.push(h);
        }
        let last = Tensor::cat(finals, 1);
        let logits = self
            .gate
            .as_ref()
            .map(|g| g.forward(last.clone()).reshape([b]));
        (self.out.forward(last).reshape([b]), logits)
    }
}
