//! The surrogate as a batched plant: B independent candidates advanced one
//! control iteration per call, on the hand-written f32 path, spread over the
//! rayon pool in contiguous chunks with preallocated scratch (no per-step
//! allocation). Stateful nets keep every candidate's h and c in two contiguous
//! `[B, H]` buffers and advance the fired candidates of a chunk in blocks that
//! share each pass over the weights.

use rayon::prelude::*;
use twintune_control::{BatchPlant, PlantError};

use crate::file::Normalisation;
use crate::net::{CandidateState, N_INPUTS, NetWeights, Scratch};
use crate::{ModelFile, SurrogateError};

/// Candidates per rayon task: below this, splitting costs more than it saves
/// (a stateful step is well under a microsecond per candidate).
const MIN_CHUNK: usize = 64;

/// Recurrent state of every candidate.
enum States {
    /// `window == 0`: h and c, `[B, H]` each.
    Stateful { h: Vec<f32>, c: Vec<f32> },
    /// Windowed nets: one ring buffer per candidate.
    Windowed(Vec<CandidateState>),
}

/// Per-chunk scratch, sized once for the chunk.
struct ChunkScratch {
    net: Scratch,
    /// Chunk-local indices and inputs of the candidates that fire this step.
    fired: Vec<u32>,
    xs: Vec<[f32; N_INPUTS]>,
    out: Vec<f32>,
}

pub struct SurrogatePlant {
    weights: NetWeights,
    norm: Normalisation,
    /// y_{n-1}, y_{n-2}, y_{n-3} in um, per candidate.
    hist: Vec<[f64; 3]>,
    states: States,
    scratch: Vec<ChunkScratch>,
    chunk: usize,
}

impl SurrogatePlant {
    pub fn new(model: &ModelFile, batch: usize) -> Result<Self, SurrogateError> {
        if batch == 0 {
            return Err(SurrogateError::Config {
                field: "batch",
                message: "must be at least 1".into(),
            });
        }
        let weights = model.weights().clone();
        let norm = *model.normalisation();
        let threads = rayon::current_num_threads().max(1);
        let chunk = batch.div_ceil(threads).max(MIN_CHUNK).min(batch);
        let scratch = (0..batch.div_ceil(chunk))
            .map(|_| ChunkScratch {
                net: weights.new_scratch(),
                fired: Vec::with_capacity(chunk),
                xs: Vec::with_capacity(chunk),
                out: Vec::with_capacity(chunk),
            })
            .collect();
        let states = Self::fresh_states(&weights, batch);
        Ok(SurrogatePlant {
            hist: vec![[norm.y_initial; 3]; batch],
            weights,
            norm,
            states,
            scratch,
            chunk,
        })
    }

    fn fresh_states(w: &NetWeights, batch: usize) -> States {
        if w.shape.window == 0 {
            let n = batch * w.shape.hidden;
            States::Stateful {
                h: vec![0.0; n],
                c: vec![0.0; n],
            }
        } else {
            States::Windowed((0..batch).map(|_| w.new_state()).collect())
        }
    }

    /// Back to the initial position and a fresh recurrent state.
    pub fn reset(&mut self) {
        self.hist.fill([self.norm.y_initial; 3]);
        self.states = Self::fresh_states(&self.weights, self.hist.len());
    }
}

/// Shifts a candidate's history after a fired step with network output `out`.
#[inline]
fn advance_hist(norm: &Normalisation, hist: &mut [f64; 3], out: f32) {
    let y = norm.position(hist[0], out);
    *hist = [y, hist[0], hist[1]];
}

impl BatchPlant for SurrogatePlant {
    fn batch_size(&self) -> usize {
        self.hist.len()
    }

    fn measure(&mut self, positions_um: &mut [f64]) -> Result<(), PlantError> {
        if positions_um.len() != self.hist.len() {
            return Err(PlantError::BatchMismatch {
                plant: self.hist.len(),
                got: positions_um.len(),
            });
        }
        for (p, h) in positions_um.iter_mut().zip(&self.hist) {
            *p = h[0];
        }
        Ok(())
    }

    fn step(&mut self, volts: &[Option<f64>], positions_um: &mut [f64]) -> Result<(), PlantError> {
        let b = self.hist.len();
        if volts.len() != b || positions_um.len() != b {
            return Err(PlantError::BatchMismatch {
                plant: b,
                got: volts.len().min(positions_um.len()),
            });
        }
        if let Some(v) = volts.iter().flatten().find(|v| !v.is_finite()) {
            return Err(PlantError::Refused {
                volts: *v,
                reason: "not a finite voltage".into(),
            });
        }
        let (w, norm, chunk) = (&self.weights, &self.norm, self.chunk);
        let hd = w.shape.hidden;
        // No event: set-and-forget, the crystal holds and the model's state
        // stays where the last pulse left it (data has one row per pulse).
        match &mut self.states {
            States::Stateful { h, c } => {
                let run = |((((hist, vs), ps), (h, c)), sc): (
                    (
                        ((&mut [[f64; 3]], &[Option<f64>]), &mut [f64]),
                        (&mut [f32], &mut [f32]),
                    ),
                    &mut ChunkScratch,
                )| {
                    sc.fired.clear();
                    sc.xs.clear();
                    for (i, (hi, v)) in hist.iter().zip(vs).enumerate() {
                        if let Some(v) = *v {
                            sc.fired.push(i as u32);
                            sc.xs.push(norm.inputs(v, hi[0], hi[1], hi[2]));
                        }
                    }
                    sc.out.clear();
                    sc.out.resize(sc.fired.len(), 0.0);
                    w.advance_stateful(&sc.fired, &sc.xs, h, c, &mut sc.out, &mut sc.net);
                    for (&i, &o) in sc.fired.iter().zip(&sc.out) {
                        advance_hist(norm, &mut hist[i as usize], o);
                    }
                    for (p, hi) in ps.iter_mut().zip(hist.iter()) {
                        *p = hi[0];
                    }
                };
                if b <= chunk {
                    run((
                        (
                            ((&mut self.hist[..], volts), positions_um),
                            (&mut h[..], &mut c[..]),
                        ),
                        &mut self.scratch[0],
                    ));
                } else {
                    self.hist
                        .par_chunks_mut(chunk)
                        .zip(volts.par_chunks(chunk))
                        .zip(positions_um.par_chunks_mut(chunk))
                        .zip(
                            h.par_chunks_mut(chunk * hd)
                                .zip(c.par_chunks_mut(chunk * hd)),
                        )
                        .zip(self.scratch.par_iter_mut())
                        .for_each(run);
                }
            }
            States::Windowed(states) => {
                let run = |((((hist, vs), ps), sts), sc): (
                    (
                        ((&mut [[f64; 3]], &[Option<f64>]), &mut [f64]),
                        &mut [CandidateState],
                    ),
                    &mut ChunkScratch,
                )| {
                    for (((hi, v), p), st) in hist.iter_mut().zip(vs).zip(ps.iter_mut()).zip(sts) {
                        if let Some(v) = *v {
                            let x = norm.inputs(v, hi[0], hi[1], hi[2]);
                            let out = w.step(st, &x, &mut sc.net);
                            advance_hist(norm, hi, out);
                        }
                        *p = hi[0];
                    }
                };
                if b <= chunk {
                    run((
                        (((&mut self.hist[..], volts), positions_um), &mut states[..]),
                        &mut self.scratch[0],
                    ));
                } else {
                    self.hist
                        .par_chunks_mut(chunk)
                        .zip(volts.par_chunks(chunk))
                        .zip(positions_um.par_chunks_mut(chunk))
                        .zip(states.par_chunks_mut(chunk))
                        .zip(self.scratch.par_iter_mut())
                        .for_each(run);
                }
            }
        }
        Ok(())
    }
}
