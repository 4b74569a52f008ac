//! The surrogate as a batched plant: B independent candidates advanced one
//! control iteration per call, on the hand-written f32 path, spread over the
//! rayon pool in contiguous chunks with preallocated scratch (no per-step
//! allocation).

use rayon::prelude::*;
use twintune_control::{BatchPlant, PlantError};

use crate::file::Normalisation;
use crate::net::{CandidateState, NetWeights, Scratch};
use crate::{ModelFile, SurrogateError};

/// Candidates per rayon task: below this, splitting costs more than it saves.
const MIN_CHUNK: usize = 32;

#[derive(Clone, Debug)]
struct Candidate {
    state: CandidateState,
    /// y_{n-1}, y_{n-2}, y_{n-3} in um.
    hist: [f64; 3],
}

pub struct SurrogatePlant {
    weights: NetWeights,
    norm: Normalisation,
    candidates: Vec<Candidate>,
    scratch: Vec<Scratch>,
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
        let chunk = batch.div_ceil(threads).max(MIN_CHUNK);
        let y0 = norm.y_initial;
        let candidates = (0..batch)
            .map(|_| Candidate {
                state: weights.new_state(),
                hist: [y0; 3],
            })
            .collect();
        let scratch = (0..batch.div_ceil(chunk))
            .map(|_| weights.new_scratch())
            .collect();
        Ok(SurrogatePlant {
            weights,
            norm,
            candidates,
            scratch,
            chunk,
        })
    }

    /// Back to the initial position and a fresh recurrent state.
    pub fn reset(&mut self) {
        let y0 = self.norm.y_initial;
        for c in &mut self.candidates {
            c.state = self.weights.new_state();
            c.hist = [y0; 3];
        }
    }
}

impl BatchPlant for SurrogatePlant {
    fn batch_size(&self) -> usize {
        self.candidates.len()
    }

    fn measure(&mut self, positions_um: &mut [f64]) -> Result<(), PlantError> {
        if positions_um.len() != self.candidates.len() {
            return Err(PlantError::BatchMismatch {
                plant: self.candidates.len(),
                got: positions_um.len(),
            });
        }
        for (p, c) in positions_um.iter_mut().zip(&self.candidates) {
            *p = c.hist[0];
        }
        Ok(())
    }

    fn step(&mut self, volts: &[Option<f64>], positions_um: &mut [f64]) -> Result<(), PlantError> {
        let b = self.candidates.len();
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
        let run = |(((cands, vs), ps), sc): (
            ((&mut [Candidate], &[Option<f64>]), &mut [f64]),
            &mut Scratch,
        )| {
            for ((c, v), p) in cands.iter_mut().zip(vs).zip(ps.iter_mut()) {
                // No event: set-and-forget, the crystal holds and the model's
                // state stays where the last pulse left it (data has one row per pulse).
                if let Some(v) = *v {
                    let x = norm.inputs(v, c.hist[0], c.hist[1], c.hist[2]);
                    let out = w.step(&mut c.state, &x, sc);
                    let y = norm.position(c.hist[0], out);
                    c.hist = [y, c.hist[0], c.hist[1]];
                }
                *p = c.hist[0];
            }
        };
        if b <= chunk {
            run((
                ((&mut self.candidates[..], volts), positions_um),
                &mut self.scratch[0],
            ));
        } else {
            self.candidates
                .par_chunks_mut(chunk)
                .zip(volts.par_chunks(chunk))
                .zip(positions_um.par_chunks_mut(chunk))
                .zip(self.scratch.par_iter_mut())
                .for_each(run);
        }
        Ok(())
    }
}
