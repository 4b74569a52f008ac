//! The surrogate as a batched plant: B independent candidates advanced one
//! control iteration per call, on the hand-written f32 path, with
//! preallocated scratch (no per-step allocation). Stateful nets keep every
//! candidate's h and c in two contiguous `[B, H]` buffers and advance the
//! fired candidates in blocks that share each pass over the weights.
//!
//! A stateful (compact) plant runs on one thread. A step of 256 candidates
//! is some 100 us of work, and splitting it over rayon's pool cost more than
//! it saved (BENCHMARKS.md: batch 256 ran at 36 GFLOP/s on two threads
//! against 44 on one, the pool's wake-up per step): cores are used by
//! running several batches at once (the worker's threads), not by splitting
//! a step. Windowed nets, whose step costs milliseconds, do split it.

use rayon::prelude::*;
use twintune_control::{BatchPlant, PlantError};

use crate::file::Normalisation;
use crate::memory::RelayMemory;
use crate::net::{CandidateState, Heads, N_INPUTS, NetWeights, Scratch};
use crate::{ModelFile, SurrogateError, Twin};

/// Recurrent state of every candidate.
enum States {
    /// `window == 0`: h and c, `[B, H]` each.
    Stateful { h: Vec<f32>, c: Vec<f32> },
    /// Windowed nets: one ring buffer per candidate.
    Windowed(Vec<CandidateState>),
}

/// Scratch sized once for the batch.
struct StepScratch {
    net: Scratch,
    /// Indices and inputs of the candidates that fire this step.
    fired: Vec<u32>,
    xs: Vec<[f32; N_INPUTS]>,
    out: Vec<Heads>,
    /// Windowed nets: the relay operator's move under each candidate's
    /// pulse.
    moves: Vec<f64>,
    /// Windowed nets: candidates per rayon task, and one scratch per task.
    chunk: usize,
    chunks: Vec<Scratch>,
}

pub struct SurrogatePlant {
    weights: NetWeights,
    norm: Normalisation,
    /// y_{n-1}, y_{n-2}, y_{n-3} in um, per candidate: the hysteretic
    /// positions after its last three pulses (the reading less its drift).
    hist: Vec<[f64; 3]>,
    /// The thermal load of the reading's drift, per candidate (drift.rs);
    /// advanced every iteration, fired or not.
    theta: Vec<f64>,
    /// Pulses each stateful candidate has fired (the gate's sequence index;
    /// a windowed candidate counts its own in its state).
    pulses: Vec<u64>,
    /// The relay memory of every candidate's pulses (memory.rs); empty for
    /// a model without one.
    memory: Vec<RelayMemory>,
    states: States,
    scratch: StepScratch,
    /// Each lane's seed of its reading noise (reading.rs), and the index of
    /// the next reading in the run (0 is the run's first measurement), which
    /// every lane takes at once.
    seeds: Vec<u64>,
    readings: u64,
    /// What moves a lane (the model's `TrainConfig::twin`).
    twin: Twin,
}

impl SurrogatePlant {
    /// A plant of `batch` lanes whose reading noise, if the model has a
    /// sensor, comes from seed 0.
    pub fn new(model: &ModelFile, batch: usize) -> Result<Self, SurrogateError> {
        Self::with_seed(model, batch, 0)
    }

    /// A plant of `batch` lanes whose reading noise comes from `seed`
    /// (every lane: [`BatchPlant::seed_lanes`] gives each its own).
    pub fn with_seed(model: &ModelFile, batch: usize, seed: u64) -> Result<Self, SurrogateError> {
        if batch == 0 {
            return Err(SurrogateError::Config {
                field: "batch",
                message: "must be at least 1".into(),
            });
        }
        let weights = model.weights().clone();
        let norm = model.normalisation().clone();
        let chunk = batch.div_ceil(rayon::current_num_threads().max(1));
        let windowed = weights.shape.window > 0;
        let scratch = StepScratch {
            chunk,
            chunks: (0..if windowed { batch.div_ceil(chunk) } else { 0 })
                .map(|_| weights.new_scratch())
                .collect(),
            net: weights.new_scratch(),
            fired: Vec::with_capacity(batch),
            xs: Vec::with_capacity(batch),
            out: Vec::with_capacity(batch),
            moves: Vec::with_capacity(if windowed { batch } else { 0 }),
        };
        let states = Self::fresh_states(&weights, batch);
        let memory = norm
            .relays
            .as_ref()
            .map_or(Vec::new(), |g| vec![g.fresh(); batch]);
        Ok(SurrogatePlant {
            memory,
            hist: vec![[norm.y_initial; 3]; batch],
            theta: vec![0.0; batch],
            pulses: vec![0; batch],
            weights,
            norm,
            states,
            scratch,
            seeds: vec![seed; batch],
            readings: 0,
            twin: model.train_config().twin,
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
        self.theta.fill(0.0);
        self.pulses.fill(0);
        self.readings = 0;
        if let Some(g) = &self.norm.relays {
            self.memory.fill(g.fresh());
        }
        self.states = Self::fresh_states(&self.weights, self.hist.len());
    }
}

/// Writes every lane's reading of the hysteretic positions `hist` plus the
/// drift of loads `theta`, through the model's sensor if it has one.
fn read(
    norm: &Normalisation,
    seeds: &[u64],
    index: u64,
    hist: &[[f64; 3]],
    theta: &[f64],
    positions_um: &mut [f64],
) {
    let drift = &norm.drift;
    let exact = hist
        .iter()
        .zip(theta)
        .map(|(h, th)| h[0] + drift.shift_um(*th));
    match &norm.reading {
        None => positions_um.iter_mut().zip(exact).for_each(|(p, y)| *p = y),
        Some(sensor) => {
            for ((p, y), &seed) in positions_um.iter_mut().zip(exact).zip(seeds) {
                *p = sensor.read(y, seed, index);
            }
        }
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
        // A run starts with its measurement: reading 0, whatever a preamble
        // stepped before it (a fused run pulses its scenarios' preambles on
        // shared steps; a lone plant pulses only its own).
        read(
            &self.norm,
            &self.seeds,
            0,
            &self.hist,
            &self.theta,
            positions_um,
        );
        self.readings = 1;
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
        let (w, norm, sc) = (&self.weights, &self.norm, &mut self.scratch);
        let hist = &mut self.hist;
        let pulses = &mut self.pulses;
        // The relay operator's move under each fired pulse, its states
        // updated: it depends on the pulses alone, not on the net.
        let relay = |memory: &mut [RelayMemory], i: usize, v: f64| match &norm.relays {
            Some(g) => g.step(&mut memory[i], v),
            None => 0.0,
        };
        let memory = &mut self.memory;
        // No event: set-and-forget, the crystal holds and the model's state
        // stays where the last pulse left it (data has one row per pulse).
        if self.twin == Twin::Preisach {
            // The operator is the model: a pulse moves it by the operator's
            // move, exactly nothing below the open thresholds.
            for (i, (hi, v)) in hist.iter_mut().zip(volts).enumerate() {
                if let Some(v) = *v {
                    let m = relay(memory, i, v);
                    *hi = [hi[0] + m, hi[0], hi[1]];
                }
            }
        } else {
            match &mut self.states {
                States::Stateful { h, c } => {
                    sc.fired.clear();
                    sc.xs.clear();
                    for (i, (hi, v)) in hist.iter().zip(volts).enumerate() {
                        if let Some(v) = *v {
                            sc.fired.push(i as u32);
                            let m = relay(memory, i, v);
                            sc.xs.push(norm.inputs(v, hi[0], hi[1], hi[2], m));
                        }
                    }
                    sc.out.clear();
                    sc.out.resize(sc.fired.len(), Heads::default());
                    w.advance_stateful(&sc.fired, &sc.xs, h, c, &mut sc.out, &mut sc.net);
                    for (&i, &o) in sc.fired.iter().zip(&sc.out) {
                        let k = &mut pulses[i as usize];
                        advance_hist(norm, &mut hist[i as usize], o.output(w.shape.gated, *k));
                        *k += 1;
                    }
                }
                States::Windowed(states) => {
                    // A windowed step is the window's recurrent products per
                    // candidate (the paper preset: milliseconds), so here the
                    // candidates are spread over rayon's pool, each chunk with
                    // its own scratch.
                    let chunk = sc.chunk;
                    sc.moves.clear();
                    sc.moves.extend(
                        volts
                            .iter()
                            .enumerate()
                            .map(|(i, v)| v.map_or(0.0, |v| relay(memory, i, v))),
                    );
                    let shares = &sc.moves;
                    hist.par_chunks_mut(chunk)
                        .zip(volts.par_chunks(chunk))
                        .zip(shares.par_chunks(chunk))
                        .zip(states.par_chunks_mut(chunk))
                        .zip(sc.chunks.par_iter_mut())
                        .for_each(|((((hist, volts), shares), states), net)| {
                            for (((hi, v), m), st) in
                                hist.iter_mut().zip(volts).zip(shares).zip(states)
                            {
                                if let Some(v) = *v {
                                    let x = norm.inputs(v, hi[0], hi[1], hi[2], *m);
                                    let out = w.step(st, &x, net);
                                    advance_hist(norm, hi, out);
                                }
                            }
                        });
                }
            }
        }
        // The drift moves every reading, fired or not; a model without one
        // reads its hysteretic position as before.
        let drift = &norm.drift;
        for (th, v) in self.theta.iter_mut().zip(volts) {
            *th = drift.advance(*th, v.unwrap_or(0.0));
        }
        read(
            norm,
            &self.seeds,
            self.readings,
            hist,
            &self.theta,
            positions_um,
        );
        self.readings += 1;
        Ok(())
    }

    fn seed_lanes(&mut self, seeds: &[u64]) -> Result<(), PlantError> {
        if seeds.len() != self.seeds.len() {
            return Err(PlantError::BatchMismatch {
                plant: self.seeds.len(),
                got: seeds.len(),
            });
        }
        self.seeds.copy_from_slice(seeds);
        Ok(())
    }
}
