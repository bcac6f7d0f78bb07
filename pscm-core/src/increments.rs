//! Observation increments: a PSCM of `Δo_t = o_t − o_{t−1}` (with `o_{−1} = o_0`, so
//! `Δo_0 = 0`) for observations that drift, such as positions. The filter sees increments;
//! forecasts of increments are summed back onto the last observation,
//! `ô_{i+h} = o_{i−1} + Σ_{j=0..h} Δô_{i+j}`. Kernels on increments stay inside the range they
//! were trained on where the raw coordinates would leave it.

use crate::Real;
use crate::features::MAX_FEATURE_INPUT;

/// `out = obs − prev` (`Δo_t` from `o_t` and `o_{t−1}`); pass `prev = obs` at t = 0.
pub fn delta<S: Real>(prev: &[S], obs: &[S], out: &mut [S]) {
    for ((o, &x), &p) in out.iter_mut().zip(obs).zip(prev) {
        *o = x - p;
    }
}

/// Turns `k` forecast increments (time-major, `k·d_o`) into forecasts of the observations in
/// place: a running sum per coordinate, started at `last` (`o_{i−1}`). Coordinates beyond
/// [`MAX_FEATURE_INPUT`] (more than any model's observation map takes) are left as they are.
pub fn integrate<S: Real>(last: &[S], forecast: &mut [S]) {
    let d_o = last.len();
    if d_o == 0 {
        return;
    }
    let mut level = [S::ZERO; MAX_FEATURE_INPUT];
    let d = d_o.min(level.len());
    level[..d].copy_from_slice(&last[..d]);
    for row in forecast.chunks_exact_mut(d_o) {
        for (l, x) in level[..d].iter_mut().zip(row.iter_mut()) {
            *l += *x;
            *x = *l;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integrate_undoes_delta() {
        // Two coordinates, three steps: o = (1, 10), (2, 8), (4, 9), (7, 9).
        let o = [[1.0f64, 10.0], [2.0, 8.0], [4.0, 9.0], [7.0, 9.0]];
        let mut d = [0.0f64; 6];
        for t in 1..4 {
            delta(&o[t - 1], &o[t], &mut d[(t - 1) * 2..t * 2]);
        }
        assert_eq!(d, [1.0, -2.0, 2.0, 1.0, 3.0, 0.0]);
        integrate(&o[0], &mut d);
        assert_eq!(d, [2.0, 8.0, 4.0, 9.0, 7.0, 9.0]);
    }
}
