//! The trained network as plain f32 arrays, and the hand-written inference path
//! over them. burn trains the network (see `model.rs`); every prediction
//! (evaluation, the plant) runs here, because one control iteration of a small
//! LSTM is a few thousand multiply-adds per candidate and burn's per-op dispatch
//! would cost more than the arithmetic.

use serde::{Deserialize, Serialize};

/// Model inputs per step, at most: V_n, y_{n-1}, y_{n-2}, y_{n-3} and the
/// relay memory's switchable share (memory.rs). A net without the memory
/// has four branches and ignores the fifth.
pub const N_INPUTS: usize = 5;

/// Shape of the network. `window == 0`: one stateful LSTM whose state is carried
/// from step to step (the compact preset). `window > 0`: the LSTM(s) run from a
/// zero state over the last `window` steps (the paper's bidirectional layer,
/// made causal by only ever seeing past and present steps).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct NetShape {
    /// Width of each input's dense branch.
    pub dense: usize,
    /// LSTM hidden size per direction.
    pub hidden: usize,
    pub bidirectional: bool,
    pub window: usize,
    /// A second output head: the logit of the probability that the pulse
    /// moves the crystal at all (more than the training data's dead-zone
    /// threshold). Where it is not positive the net predicts no move, so the
    /// closed loop meets the crystal's dead zone instead of a small move for
    /// every pulse. Models written before format version 2 have none.
    #[serde(default)]
    pub gated: bool,
    /// A fifth input: the share of the Preisach relay grid the pulse would
    /// switch (memory.rs). Models written before format version 4 have none.
    #[serde(default)]
    pub memory: bool,
}

impl NetShape {
    /// Inputs with a branch each.
    pub fn inputs(&self) -> usize {
        if self.memory { N_INPUTS } else { N_INPUTS - 1 }
    }
    pub fn features(&self) -> usize {
        self.inputs() * self.dense
    }
    pub fn directions(&self) -> usize {
        if self.bidirectional { 2 } else { 1 }
    }
    /// Multiply-adds of one forward step for one candidate (the window's input
    /// projections are cached, so a windowed step costs one projection per
    /// direction plus `window` recurrent products).
    pub fn macs_per_step(&self) -> usize {
        let g = 4 * self.hidden;
        let branch = self.features();
        let proj = self.features() * g * self.directions();
        let recur_steps = if self.window == 0 { 1 } else { self.window };
        let recur = recur_steps * self.hidden * g * self.directions();
        let out = self.hidden * self.directions();
        branch + proj + recur + out
    }
}

/// Weights of one LSTM direction, gate order i, f, g, o.
#[derive(Clone, Debug, PartialEq)]
pub struct LstmWeights {
    /// [features, 4H] row-major.
    pub wx: Vec<f32>,
    /// [H, 4H] row-major.
    pub wh: Vec<f32>,
    /// [4H], the input and hidden biases summed.
    pub b: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct NetWeights {
    pub shape: NetShape,
    /// [inputs, dense]: branch k is `tanh(w[k] * x_k + b[k])`.
    pub branch_w: Vec<f32>,
    pub branch_b: Vec<f32>,
    /// One per direction (forward first).
    pub lstm: Vec<LstmWeights>,
    /// [H * directions].
    pub out_w: Vec<f32>,
    pub out_b: f32,
    /// The move gate's head, [H * directions] (empty when `shape.gated` is
    /// false).
    pub gate_w: Vec<f32>,
    pub gate_b: f32,
}

impl NetWeights {
    /// The tensors in file order with their lengths; the file format is this
    /// list concatenated as little-endian f32.
    pub fn tensors(&self) -> Vec<(&'static str, &[f32])> {
        let mut v: Vec<(&'static str, &[f32])> =
            vec![("branch_w", &self.branch_w), ("branch_b", &self.branch_b)];
        for (d, l) in self.lstm.iter().enumerate() {
            let (wx, wh, b) = if d == 0 {
                ("lstm_fwd_wx", "lstm_fwd_wh", "lstm_fwd_b")
            } else {
                ("lstm_rev_wx", "lstm_rev_wh", "lstm_rev_b")
            };
            v.push((wx, &l.wx));
            v.push((wh, &l.wh));
            v.push((b, &l.b));
        }
        v.push(("out_w", &self.out_w));
        v.push(("out_b", std::slice::from_ref(&self.out_b)));
        if self.shape.gated {
            v.push(("gate_w", &self.gate_w));
            v.push(("gate_b", std::slice::from_ref(&self.gate_b)));
        }
        v
    }

    /// Expected length of every tensor in file order, from the shape alone.
    pub fn expected_lengths(shape: &NetShape) -> Vec<usize> {
        let f = shape.features();
        let g = 4 * shape.hidden;
        let mut v = vec![f, f];
        for _ in 0..shape.directions() {
            v.extend([f * g, shape.hidden * g, g]);
        }
        v.push(shape.hidden * shape.directions());
        v.push(1);
        if shape.gated {
            v.push(shape.hidden * shape.directions());
            v.push(1);
        }
        v
    }

    /// Rebuilds the weights from the flat file payload (lengths already checked).
    pub fn from_flat(shape: NetShape, flat: &[f32]) -> NetWeights {
        let lens = Self::expected_lengths(&shape);
        let mut parts = Vec::with_capacity(lens.len());
        let mut at = 0;
        for l in lens {
            parts.push(flat[at..at + l].to_vec());
            at += l;
        }
        let mut it = parts.into_iter();
        let branch_w = it.next().expect("branch_w");
        let branch_b = it.next().expect("branch_b");
        let lstm = (0..shape.directions())
            .map(|_| LstmWeights {
                wx: it.next().expect("wx"),
                wh: it.next().expect("wh"),
                b: it.next().expect("b"),
            })
            .collect();
        let out_w = it.next().expect("out_w");
        let out_b = it.next().expect("out_b")[0];
        let (gate_w, gate_b) = if shape.gated {
            (it.next().expect("gate_w"), it.next().expect("gate_b")[0])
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
}

/// tanh as a clamped rational function (the coefficients of Eigen's float
/// tanh, error ~1e-7): branch-free, so the gate loops vectorise, and several
/// times cheaper than libm's, which dominated the step time.
#[inline(always)]
pub(crate) fn fast_tanh(x: f32) -> f32 {
    const A: [f32; 7] = [
        4.893_524_6e-3,
        6.372_619_3e-4,
        1.485_722_4e-5,
        5.122_297e-8,
        -8.604_672e-11,
        2.000_188e-13,
        -2.760_768_5e-16,
    ];
    const B: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347_1e-4, 1.198_258_4e-6];
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let mut p = A[6];
    for a in A[..6].iter().rev() {
        p = p * x2 + a;
    }
    let p = p * x;
    let q = ((B[3] * x2 + B[2]) * x2 + B[1]) * x2 + B[0];
    p / q
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    0.5 + 0.5 * fast_tanh(0.5 * x)
}

/// `z[..] += a * w[..]`, the inner loop of every product here; written over
/// equal-length slices so the compiler vectorises it.
#[inline(always)]
fn axpy(z: &mut [f32], a: f32, w: &[f32]) {
    for (zi, wi) in z.iter_mut().zip(w) {
        *zi += a * wi;
    }
}

/// Branch features of one step: `feat[k*D + j] = tanh(w[k,j] * x[k] + b[k,j])`.
#[inline(always)]
pub fn branch_features(w: &NetWeights, x: &[f32; N_INPUTS], feat: &mut [f32]) {
    let d = w.shape.dense;
    // Zipped chunks, not indices: no bounds checks, so the loop vectorises.
    for (((f, wk), bk), &xk) in feat
        .chunks_exact_mut(d)
        .zip(w.branch_w.chunks_exact(d))
        .zip(w.branch_b.chunks_exact(d))
        .zip(x)
    {
        for ((fj, &wj), &bj) in f.iter_mut().zip(wk).zip(bk) {
            *fj = fast_tanh(wj * xk + bj);
        }
    }
}

/// `z = b + feat · wx`, [4H].
#[inline(always)]
pub fn project(l: &LstmWeights, feat: &[f32], z: &mut [f32]) {
    let g = z.len();
    z.copy_from_slice(&l.b);
    for (i, &a) in feat.iter().enumerate() {
        if a != 0.0 {
            axpy(z, a, &l.wx[i * g..(i + 1) * g]);
        }
    }
}

/// One LSTM cell update from a precomputed input projection `zx` ([4H]);
/// `z` is scratch of the same size. Updates `h` and `c` ([H]) in place.
pub fn cell(l: &LstmWeights, zx: &[f32], h: &mut [f32], c: &mut [f32], z: &mut [f32]) {
    let hd = h.len();
    let g = 4 * hd;
    z.copy_from_slice(zx);
    for (i, &a) in h.iter().enumerate() {
        if a != 0.0 {
            axpy(z, a, &l.wh[i * g..(i + 1) * g]);
        }
    }
    gates(z, h, c);
}

/// Candidates a block pass advances at once: every weight row loaded serves
/// this many candidates, which is what makes a batch cheaper per candidate
/// than one candidate alone (a lone step streams all weights for one use each).
pub const BLOCK: usize = 6;

/// Per-candidate recurrent state of the inference path.
#[derive(Clone, Debug)]
pub struct CandidateState {
    /// Stateful shape: h and c of the LSTM ([H] each).
    h: Vec<f32>,
    c: Vec<f32>,
    /// Windowed shape: ring buffer of the last `window` input projections,
    /// `[window, directions, 4H]`, and how many steps it holds.
    ring: Vec<f32>,
    filled: usize,
    head: usize,
    /// Pulses this candidate has seen: the index into the gate's sequence.
    pulses: u64,
}

/// Scratch reused across steps so a step allocates nothing.
#[derive(Clone, Debug)]
pub struct Scratch {
    feat: Vec<f32>,
    z: Vec<f32>,
    zx: Vec<f32>,
    h: Vec<f32>,
    c: Vec<f32>,
    hcat: Vec<f32>,
    /// Block pass inputs transposed, `[features + H, BLOCK]`: row i holds
    /// input i of every candidate in the block.
    xt: Vec<f32>,
    /// Block pass gate pre-activations, `[BLOCK, 4H]`.
    zb: Vec<f32>,
}

impl NetWeights {
    pub fn new_state(&self) -> CandidateState {
        let s = &self.shape;
        let g = 4 * s.hidden;
        CandidateState {
            h: vec![0.0; s.hidden],
            c: vec![0.0; s.hidden],
            ring: vec![0.0; s.window * s.directions() * g],
            filled: 0,
            head: 0,
            pulses: 0,
        }
    }

    pub fn new_scratch(&self) -> Scratch {
        let s = &self.shape;
        let g = 4 * s.hidden;
        Scratch {
            feat: vec![0.0; s.features()],
            z: vec![0.0; g],
            zx: vec![0.0; g],
            h: vec![0.0; s.hidden],
            c: vec![0.0; s.hidden],
            hcat: vec![0.0; s.hidden * s.directions()],
            xt: vec![0.0; (s.features() + s.hidden) * BLOCK],
            zb: vec![0.0; BLOCK * g],
        }
    }

    /// Advances one candidate by one step on normalised inputs and returns the
    /// normalised output, the gate applied (its `pulses`-th pulse). Depends
    /// only on this and earlier inputs (causal).
    pub fn step(&self, st: &mut CandidateState, x: &[f32; N_INPUTS], sc: &mut Scratch) -> f32 {
        let heads = self.step_heads(st, x, sc);
        let out = heads.output(self.shape.gated, st.pulses);
        st.pulses += 1;
        out
    }

    /// [`Self::step`] without the gate applied: both heads, and the pulse
    /// count left as it was.
    pub fn step_heads(
        &self,
        st: &mut CandidateState,
        x: &[f32; N_INPUTS],
        sc: &mut Scratch,
    ) -> Heads {
        if self.shape.window == 0 {
            // The same kernel as the batched plant, so a lone candidate and a
            // batch agree bitwise.
            let mut out = [Heads::default()];
            self.advance_stateful(
                &[0],
                std::slice::from_ref(x),
                &mut st.h,
                &mut st.c,
                &mut out,
                sc,
            );
            return out[0];
        }
        #[cfg(target_arch = "x86_64")]
        {
            // The workspace builds for baseline x86-64 (SSE2); AVX2+FMA roughly
            // doubles the products where the CPU has them.
            if has_avx2_fma() {
                // SAFETY: the features were just detected on this CPU.
                return unsafe { self.step_windowed_avx2(st, x, sc) };
            }
        }
        self.step_windowed(st, x, sc)
    }

    /// Advances the stateful (`window == 0`) candidates `idx` by one step:
    /// candidate `idx[k]` has inputs `xs[k]`, its state in rows `idx[k]` of `h`
    /// and `c` (`[n, H]` each, contiguous), and gets its output in `out[k]`.
    /// The result of a candidate does not depend on which others it shares a
    /// block with: every output element is summed in the same order.
    pub fn advance_stateful(
        &self,
        idx: &[u32],
        xs: &[[f32; N_INPUTS]],
        h: &mut [f32],
        c: &mut [f32],
        out: &mut [Heads],
        sc: &mut Scratch,
    ) {
        assert_eq!(self.shape.window, 0, "advance_stateful on a windowed net");
        assert!(idx.len() == xs.len() && idx.len() == out.len());
        #[cfg(target_arch = "x86_64")]
        {
            if has_avx2_fma() {
                // SAFETY: the features were just detected on this CPU.
                return unsafe { self.advance_avx2(idx, xs, h, c, out, sc) };
            }
        }
        self.advance_impl::<false>(idx, xs, h, c, out, sc)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn advance_avx2(
        &self,
        idx: &[u32],
        xs: &[[f32; N_INPUTS]],
        h: &mut [f32],
        c: &mut [f32],
        out: &mut [Heads],
        sc: &mut Scratch,
    ) {
        self.advance_impl::<true>(idx, xs, h, c, out, sc)
    }

    #[inline(always)]
    fn advance_impl<const FUSED: bool>(
        &self,
        idx: &[u32],
        xs: &[[f32; N_INPUTS]],
        h: &mut [f32],
        c: &mut [f32],
        out: &mut [Heads],
        sc: &mut Scratch,
    ) {
        let mut at = 0;
        while at < idx.len() {
            let (i, x, o) = (&idx[at..], &xs[at..], &mut out[at..]);
            at += match i.len() {
                n if n >= 6 => self.block::<6, 16, FUSED>(i, x, h, c, o, sc),
                n if n >= 4 => self.block::<4, 16, FUSED>(i, x, h, c, o, sc),
                n if n >= 2 => self.block::<2, 32, FUSED>(i, x, h, c, o, sc),
                _ => self.block::<1, 64, FUSED>(i, x, h, c, o, sc),
            };
        }
    }

    /// One pass over the weights for the first K candidates of `idx`; returns K.
    #[inline(always)]
    fn block<const K: usize, const T: usize, const FUSED: bool>(
        &self,
        idx: &[u32],
        xs: &[[f32; N_INPUTS]],
        h: &mut [f32],
        c: &mut [f32],
        out: &mut [Heads],
        sc: &mut Scratch,
    ) -> usize {
        let hd = self.shape.hidden;
        let g = 4 * hd;
        let f = self.shape.features();
        let l = &self.lstm[0];
        for k in 0..K {
            branch_features(self, &xs[k], &mut sc.feat);
            let row = idx[k] as usize * hd;
            for (i, &a) in sc.feat.iter().enumerate() {
                sc.xt[i * K + k] = a;
            }
            for (i, &a) in h[row..row + hd].iter().enumerate() {
                sc.xt[(f + i) * K + k] = a;
            }
            sc.zb[k * g..(k + 1) * g].copy_from_slice(&l.b);
        }
        let zb = &mut sc.zb[..K * g];
        // Input products first, then recurrent: the order the unbatched
        // projection + cell used, so each element's sum is unchanged.
        accumulate::<K, T, FUSED>(&l.wx, &sc.xt[..f * K], zb, g);
        accumulate::<K, T, FUSED>(&l.wh, &sc.xt[f * K..(f + hd) * K], zb, g);
        for k in 0..K {
            let row = idx[k] as usize * hd;
            let (hk, ck) = (&mut h[row..row + hd], &mut c[row..row + hd]);
            gates(&zb[k * g..(k + 1) * g], hk, ck);
            out[k] = self.heads_of(hk);
        }
        K
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn step_windowed_avx2(
        &self,
        st: &mut CandidateState,
        x: &[f32; N_INPUTS],
        sc: &mut Scratch,
    ) -> Heads {
        self.step_windowed(st, x, sc)
    }

    #[inline(always)]
    fn step_windowed(
        &self,
        st: &mut CandidateState,
        x: &[f32; N_INPUTS],
        sc: &mut Scratch,
    ) -> Heads {
        let s = self.shape;
        branch_features(self, x, &mut sc.feat);
        let g = 4 * s.hidden;
        let dirs = s.directions();
        // Cache this step's input projections in the ring buffer: the window
        // slides, so each step's projection is computed once, not `window` times.
        let slot = st.head;
        for d in 0..dirs {
            let at = (slot * dirs + d) * g;
            project(&self.lstm[d], &sc.feat, &mut st.ring[at..at + g]);
        }
        st.head = (st.head + 1) % s.window;
        st.filled = (st.filled + 1).min(s.window);
        // Oldest-to-newest slot order of the steps in the window.
        let n = st.filled;
        let first = (slot + s.window + 1 - n) % s.window;
        for d in 0..dirs {
            sc.h.fill(0.0);
            sc.c.fill(0.0);
            for k in 0..n {
                // Forward runs oldest to newest, reverse newest to oldest; both
                // end having seen the whole window.
                let idx = if d == 0 { k } else { n - 1 - k };
                let sl = (first + idx) % s.window;
                let at = (sl * dirs + d) * g;
                sc.zx.copy_from_slice(&st.ring[at..at + g]);
                cell(&self.lstm[d], &sc.zx, &mut sc.h, &mut sc.c, &mut sc.z);
            }
            sc.hcat[d * s.hidden..(d + 1) * s.hidden].copy_from_slice(&sc.h);
        }
        self.heads_of(&sc.hcat)
    }

    /// Both heads from the last hidden vector (the gate's logit 0 for an
    /// ungated net).
    #[inline(always)]
    fn heads_of(&self, h: &[f32]) -> Heads {
        Heads {
            increment: self.out_b + dot(&self.out_w, h),
            logit: if self.shape.gated {
                self.gate_b + dot(&self.gate_w, h)
            } else {
                0.0
            },
        }
    }
}

/// The two outputs of one step: the normalised increment and the move gate's
/// logit.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Heads {
    pub increment: f32,
    pub logit: f32,
}

impl Heads {
    /// What the plant takes from the candidate's `pulse`-th pulse: the
    /// increment, or 0 (no move: gated nets are trained on an uncentred
    /// increment) where the gate shuts.
    ///
    /// The gate opens where its probability exceeds the pulse's value of a
    /// golden-ratio (Weyl) sequence, 0.5 for the first pulse: over a run a
    /// pulse the gate gives p moves in a share p of its firings, as the
    /// crystal near a threshold does, where a fixed 0.5 would never move it
    /// below p = 0.5 and always above (the loop on the model then kept firing
    /// through a dead zone wider than the crystal's). The sequence is indexed
    /// by the candidate's own pulses, so a result needs no random stream and
    /// does not depend on its batch or its batch-mates, and every candidate
    /// meets the same numbers at the same pulse (common random numbers).
    #[inline(always)]
    pub fn output(self, gated: bool, pulse: u64) -> f32 {
        if gated && sigmoid_exact(self.logit) <= gate_threshold(pulse) {
            return 0.0;
        }
        self.increment
    }
}

/// The gate's threshold at a candidate's `pulse`-th pulse: frac(0.5 + k phi),
/// phi the golden ratio's fractional part, in f64 so it stays exact for any
/// run length.
#[inline(always)]
pub fn gate_threshold(pulse: u64) -> f32 {
    const PHI: f64 = 0.618_033_988_749_894_9;
    (0.5 + (pulse % (1 << 40)) as f64 * PHI).fract() as f32
}

#[inline(always)]
fn sigmoid_exact(z: f32) -> f32 {
    1.0 / (1.0 + (-z).exp())
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn has_avx2_fma() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

#[inline(always)]
fn madd<const FUSED: bool>(a: f32, b: f32, acc: f32) -> f32 {
    // Fused only inside the AVX2+FMA entry points, where it is one instruction
    // (elsewhere `mul_add` would be a libm call).
    if FUSED {
        a.mul_add(b, acc)
    } else {
        acc + a * b
    }
}

/// `z[k, :] += Σ_i xt[i, k] * w[i, :]` for K candidates, i ascending: a small
/// GEMM, register-tiled so each loaded weight row serves all K candidates.
/// `w` is `[n, g]`, `xt` `[n, K]`, `z` `[K, g]`. The tile is T outputs wide,
/// K * T = 64 accumulators (8 AVX2 vectors): enough independent chains to hide
/// the FMA latency, few enough to stay in registers.
#[inline(always)]
fn accumulate<const K: usize, const T: usize, const FUSED: bool>(
    w: &[f32],
    xt: &[f32],
    z: &mut [f32],
    g: usize,
) {
    let tiles = g / T;
    for t in 0..tiles {
        let j0 = t * T;
        let mut acc = [[0.0f32; T]; K];
        for (k, a) in acc.iter_mut().enumerate() {
            a.copy_from_slice(&z[k * g + j0..k * g + j0 + T]);
        }
        for (wr, xk) in w.chunks_exact(g).zip(xt.chunks_exact(K)) {
            let wt: &[f32; T] = wr[j0..j0 + T].try_into().expect("tile");
            for (a, &x) in acc.iter_mut().zip(xk) {
                for (al, &wl) in a.iter_mut().zip(wt) {
                    *al = madd::<FUSED>(x, wl, *al);
                }
            }
        }
        for (k, a) in acc.iter().enumerate() {
            z[k * g + j0..k * g + j0 + T].copy_from_slice(a);
        }
    }
    // Shapes whose 4H is no multiple of the tile: the rest column by column,
    // same order.
    for j in tiles * T..g {
        for k in 0..K {
            let mut s = z[k * g + j];
            for (wr, xk) in w.chunks_exact(g).zip(xt.chunks_exact(K)) {
                s = madd::<FUSED>(xk[k], wr[j], s);
            }
            z[k * g + j] = s;
        }
    }
}

/// LSTM gates from the pre-activations `z` ([4H], order i, f, g, o); updates
/// `h` and `c` ([H]) in place.
#[inline(always)]
fn gates(z: &[f32], h: &mut [f32], c: &mut [f32]) {
    let hd = h.len();
    let (zi, rest) = z.split_at(hd);
    let (zf, rest) = rest.split_at(hd);
    let (zg, zo) = rest.split_at(hd);
    let zo = &zo[..hd];
    for (((((hj, cj), &zi), &zf), &zg), &zo) in h
        .iter_mut()
        .zip(c.iter_mut())
        .zip(zi)
        .zip(zf)
        .zip(zg)
        .zip(zo)
    {
        let ig = sigmoid(zi);
        let fg = sigmoid(zf);
        let gg = fast_tanh(zg);
        let og = sigmoid(zo);
        *cj = fg * *cj + ig * gg;
        *hj = og * fast_tanh(*cj);
    }
}

#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;
    use rand::{Rng, SeedableRng};

    pub(crate) fn random_weights(shape: NetShape, seed: u64) -> NetWeights {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let lens = NetWeights::expected_lengths(&shape);
        let flat: Vec<f32> = (0..lens.iter().sum::<usize>())
            .map(|_| rng.random_range(-0.5..0.5))
            .collect();
        NetWeights::from_flat(shape, &flat)
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::random_weights;
    use super::*;

    fn run(w: &NetWeights, xs: &[[f32; N_INPUTS]]) -> Vec<f32> {
        let mut st = w.new_state();
        let mut sc = w.new_scratch();
        xs.iter().map(|x| w.step(&mut st, x, &mut sc)).collect()
    }

    #[test]
    fn fast_tanh_matches_libm() {
        let worst = (-2000..=2000)
            .map(|i| i as f32 * 0.005)
            .map(|x| (fast_tanh(x) - x.tanh()).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 2e-6, "{worst}");
        assert!((fast_tanh(50.0) - 1.0).abs() < 1e-6 && (fast_tanh(-50.0) + 1.0).abs() < 1e-6);
    }

    #[test]
    fn changing_a_future_input_leaves_past_outputs_unchanged() {
        for shape in [
            NetShape {
                dense: 3,
                hidden: 4,
                bidirectional: false,
                window: 0,
                gated: false,
                memory: false,
            },
            NetShape {
                dense: 3,
                hidden: 4,
                bidirectional: true,
                window: 3,
                gated: false,
                memory: false,
            },
        ] {
            let w = random_weights(shape, 7);
            let mut xs: Vec<[f32; N_INPUTS]> = (0..10)
                .map(|i| [i as f32 * 0.1, 0.2, -0.3, 0.05 * i as f32, 0.0])
                .collect();
            let a = run(&w, &xs);
            xs[6] = [5.0, -5.0, 5.0, -5.0, 0.0];
            let b = run(&w, &xs);
            assert_eq!(a[..6], b[..6], "{shape:?}");
            assert_ne!(a[6], b[6], "{shape:?}");
        }
    }

    #[test]
    fn block_pass_gives_each_candidate_its_lone_result_bitwise() {
        // hidden 3: 4H = 12 is below every tile (column tail only); 8: tiles
        // and no tail; 5: 4H = 20, tiles for K = 4 plus a tail.
        for hidden in [3, 8, 5] {
            let shape = NetShape {
                dense: 2,
                hidden,
                bidirectional: false,
                window: 0,
                gated: false,
                memory: false,
            };
            let w = random_weights(shape, 11);
            // 9 candidates go in blocks of 6, 2 and 1; 11 in blocks of 6, 4 and 1.
            for n in [9, 11] {
                let (mut h, mut c) = (vec![0.0; n * hidden], vec![0.0; n * hidden]);
                let mut sc = w.new_scratch();
                let mut lone: Vec<_> = (0..n).map(|_| w.new_state()).collect();
                let idx: Vec<u32> = (0..n as u32).collect();
                for step in 0..4 {
                    let xs: Vec<[f32; N_INPUTS]> = (0..n)
                        .map(|k| {
                            [
                                0.3 * k as f32 - 0.5,
                                0.1 * step as f32,
                                -0.2,
                                0.05 * k as f32,
                                0.0,
                            ]
                        })
                        .collect();
                    let mut out = vec![Heads::default(); n];
                    w.advance_stateful(&idx, &xs, &mut h, &mut c, &mut out, &mut sc);
                    for k in 0..n {
                        assert_eq!(
                            out[k],
                            w.step_heads(&mut lone[k], &xs[k], &mut sc),
                            "hidden {hidden} candidate {k}"
                        );
                    }
                }
                assert_eq!(h[hidden..2 * hidden], lone[1].h[..]);
            }
        }
    }

    #[test]
    fn the_gate_opens_on_a_share_of_pulses_equal_to_its_probability() {
        // logit ln(p / (1 - p)): over 1000 pulses the Weyl sequence opens the
        // gate on p of them, within a few pulses.
        for p in [0.05f32, 0.3, 0.5, 0.8] {
            let heads = Heads {
                increment: 1.0,
                logit: (p / (1.0 - p)).ln(),
            };
            let open = (0..1000).filter(|&k| heads.output(true, k) == 1.0).count();
            assert!((open as f32 - 1000.0 * p).abs() <= 5.0, "p {p}: {open}");
        }
        let sure = Heads {
            increment: 2.0,
            logit: 30.0,
        };
        assert!((0..100).all(|k| sure.output(true, k) == 2.0));
        assert_eq!(
            Heads {
                increment: 2.0,
                logit: -30.0
            }
            .output(true, 7),
            0.0
        );
        assert_eq!(
            Heads {
                increment: 2.0,
                logit: -30.0
            }
            .output(false, 7),
            2.0,
            "an ungated net ignores the logit"
        );
        assert_eq!(
            gate_threshold(0),
            0.5,
            "the first pulse: the likelier outcome"
        );
    }

    #[test]
    fn windowed_net_forgets_steps_older_than_its_window() {
        let shape = NetShape {
            dense: 2,
            hidden: 3,
            bidirectional: true,
            window: 2,
            gated: false,
            memory: false,
        };
        let w = random_weights(shape, 3);
        let base: Vec<[f32; N_INPUTS]> = (0..6)
            .map(|i| [0.1 * i as f32, 0.0, 0.1, -0.1, 0.0])
            .collect();
        let mut other = base.clone();
        other[1] = [3.0, 3.0, 3.0, 3.0, 0.0];
        let (a, b) = (run(&w, &base), run(&w, &other));
        assert_ne!(a[2], b[2]);
        assert_eq!(a[3..], b[3..]);
    }
}
