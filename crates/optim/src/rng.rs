//! Random streams keyed by (seed, stream kind, stream index, step).
//!
//! Every step of every chain or population draws from its own freshly
//! derived generator, so the state to persist is just the key (no generator
//! state), and nothing depends on the order results arrive in or on how many
//! workers computed them.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Bounds;

/// Which family of streams a generator belongs to; keeps e.g. chain 3's
/// proposals apart from population 3's children under the same seed.
#[derive(Clone, Copy)]
#[repr(u64)]
pub(crate) enum Stream {
    Walk = 0x5257,
    Genetic = 0x4741,
    Start = 0x5354,
    Hypercube = 0x4c48,
    Bo = 0x424f,
}

#[inline]
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A generator for one (seed, stream, index, step); a pure function of them.
pub(crate) fn stream_rng(seed: u64, stream: Stream, index: u64, step: u64) -> ChaCha8Rng {
    // Chained mixing: each word depends on all key parts before it.
    let a = splitmix64(seed ^ splitmix64(stream as u64));
    let b = splitmix64(a ^ index);
    let c = splitmix64(b ^ step);
    let d = splitmix64(c ^ 0x7477_696e_7475_6e65); // "twintune"
    let mut key = [0u8; 32];
    for (chunk, w) in key.chunks_exact_mut(8).zip([a, b, c, d]) {
        chunk.copy_from_slice(&w.to_le_bytes());
    }
    ChaCha8Rng::from_seed(key)
}

/// A uniform point in Lambda.
pub(crate) fn uniform_point(rng: &mut impl Rng, bounds: &Bounds) -> Vec<f64> {
    (0..bounds.dim())
        .map(|i| bounds.lo[i] + rng.random::<f64>() * bounds.width(i))
        .collect()
}

/// A standard normal draw (Box-Muller; avoids a distribution crate for one
/// use).
pub(crate) fn standard_normal(rng: &mut impl Rng) -> f64 {
    // 1 - u is in (0, 1], so ln never sees 0.
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// `n` points spread over Lambda by Latin hypercube sampling: along every
/// parameter each of the `n` equal slices holds exactly one point. Pure
/// function of (bounds, n, seed).
pub fn latin_hypercube(bounds: &Bounds, n: usize, seed: u64) -> Vec<Vec<f64>> {
    latin_hypercube_from(
        &mut stream_rng(seed, Stream::Hypercube, n as u64, 0),
        bounds,
        n,
    )
}

pub(crate) fn latin_hypercube_from(rng: &mut impl Rng, bounds: &Bounds, n: usize) -> Vec<Vec<f64>> {
    let mut points = vec![vec![0.0; bounds.dim()]; n];
    let mut perm: Vec<usize> = (0..n).collect();
    for i in 0..bounds.dim() {
        // Fisher-Yates, written out so the draw sequence is fixed by this
        // crate rather than by a library's shuffle implementation.
        for j in (1..n).rev() {
            let k = rng.random_range(0..=j);
            perm.swap(j, k);
        }
        let slice = bounds.width(i) / n as f64;
        for (p, &cell) in points.iter_mut().zip(&perm) {
            let x = bounds.lo[i] + (cell as f64 + rng.random::<f64>()) * slice;
            p[i] = bounds.clip(i, x);
        }
    }
    points
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_rng_is_a_pure_function_of_its_key() {
        let x: u64 = stream_rng(7, Stream::Walk, 3, 11).random();
        let y: u64 = stream_rng(7, Stream::Walk, 3, 11).random();
        assert_eq!(x, y);
        let others = [
            stream_rng(8, Stream::Walk, 3, 11).random::<u64>(),
            stream_rng(7, Stream::Genetic, 3, 11).random::<u64>(),
            stream_rng(7, Stream::Walk, 4, 11).random::<u64>(),
            stream_rng(7, Stream::Walk, 3, 12).random::<u64>(),
        ];
        assert!(others.iter().all(|&o| o != x));
    }

    #[test]
    fn latin_hypercube_puts_one_point_in_every_slice() {
        let b = Bounds::new(vec![0.0, -10.0, 5.0], vec![1.0, 10.0, 6.0], &[]).unwrap();
        let n = 16;
        let pts = latin_hypercube(&b, n, 42);
        assert_eq!(pts.len(), n);
        for i in 0..b.dim() {
            let mut cells: Vec<usize> = pts
                .iter()
                .map(|p| (((p[i] - b.lo[i]) / b.width(i)) * n as f64).floor() as usize)
                .map(|c| c.min(n - 1))
                .collect();
            cells.sort();
            assert_eq!(cells, (0..n).collect::<Vec<_>>(), "parameter {i}");
        }
        assert_eq!(pts, latin_hypercube(&b, n, 42));
        assert_ne!(pts, latin_hypercube(&b, n, 43));
    }

    #[test]
    fn standard_normal_has_unit_spread() {
        let mut rng = stream_rng(1, Stream::Genetic, 0, 0);
        let xs: Vec<f64> = (0..20_000).map(|_| standard_normal(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }
}
