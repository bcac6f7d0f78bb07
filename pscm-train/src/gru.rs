//! One GRU cell (Cho et al. 2014, in PyTorch's convention) with its derivatives, for both of
//! pscm's GRUs: the forecasting baseline ([`crate::eval::baselines::Gru`]) and the GRU policy
//! ([`crate::control::gru_policy`]).
//!
//! `r = σ(W_r x + U_r h + b_r)`, `z = σ(W_z x + U_z h + b_z)`,
//! `n = tanh(W_n x + b_n + r ⊙ g)` with `g = U_n h + b_hn`, `h' = (1 − z) ⊙ n + z ⊙ h`.
//!
//! The parameters are one flat row-major vector, W (3H×n_in, gates r, z, n), U (3H×H),
//! b (3H), b_hn (H): the layout of the `cell` of a GRU agent's `policy.json`. Reverse mode
//! ([`GruCell::backward`]) serves back-propagation through time; forward mode
//! ([`GruCell::jvp`]) the Fisher-vector products of TRPO. Both are checked against finite
//! differences below.

/// `Σ a_j b_j` with eight partial sums (lets the compiler vectorise).
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// `y += α x`.
pub fn axpy(y: &mut [f64], alpha: f64, x: &[f64]) {
    for (a, b) in y.iter_mut().zip(x) {
        *a += alpha * b;
    }
}

/// σ(x) = 1 / (1 + e^{−x}).
pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The gates, in the order their rows are stored.
const R: usize = 0;
const Z: usize = 1;
const N: usize = 2;

/// The sizes of a cell: input n_in and hidden H.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GruCell {
    /// Input dimension.
    pub n_in: usize,
    /// Hidden size H.
    pub hidden: usize,
}

/// What a step keeps for its derivatives: its input, the state it started from, the gates,
/// `g = U_n h + b_hn` and the new state.
#[derive(Clone, Debug, Default)]
pub struct CellTape {
    /// x.
    pub x: Vec<f64>,
    /// h.
    pub h: Vec<f64>,
    /// r.
    pub r: Vec<f64>,
    /// z.
    pub z: Vec<f64>,
    /// n.
    pub n: Vec<f64>,
    /// U_n h + b_hn.
    pub g: Vec<f64>,
    /// h'.
    pub out: Vec<f64>,
}

impl GruCell {
    /// Number of parameters: 3H·n_in + 3H² + 4H.
    pub fn len(self) -> usize {
        let (h, i) = (self.hidden, self.n_in);
        3 * h * i + 3 * h * h + 4 * h
    }

    /// Whether the cell has no parameters (H = 0).
    pub fn is_empty(self) -> bool {
        self.len() == 0
    }

    /// Where W, U, b and b_hn start.
    fn offsets(self) -> [usize; 4] {
        let (h, i) = (self.hidden, self.n_in);
        [0, 3 * h * i, 3 * h * (i + h), 3 * h * (i + h) + 3 * h]
    }

    /// Row `j` of gate `gate` in W.
    fn w_row(self, p: &[f64], gate: usize, j: usize) -> &[f64] {
        let row = gate * self.hidden + j;
        &p[row * self.n_in..(row + 1) * self.n_in]
    }

    /// Row `j` of gate `gate` in U.
    fn u_row(self, p: &[f64], gate: usize, j: usize) -> &[f64] {
        let ou = self.offsets()[1];
        let row = gate * self.hidden + j;
        &p[ou + row * self.hidden..ou + (row + 1) * self.hidden]
    }

    /// The gates of unit j: (r_j, z_j, g_j, n_j).
    fn unit(self, p: &[f64], x: &[f64], h: &[f64], j: usize) -> (f64, f64, f64, f64) {
        let [_, _, ob, obh] = self.offsets();
        let hd = self.hidden;
        let pre = |gate: usize| {
            p[ob + gate * hd + j] + dot(self.w_row(p, gate, j), x) + dot(self.u_row(p, gate, j), h)
        };
        let (r, z) = (sigmoid(pre(R)), sigmoid(pre(Z)));
        let g = p[obh + j] + dot(self.u_row(p, N, j), h);
        let n = (p[ob + N * hd + j] + dot(self.w_row(p, N, j), x) + r * g).tanh();
        (r, z, g, n)
    }

    /// h' from h on input x, into `out`, keeping nothing: the bits of [`GruCell::forward_tape`].
    pub fn forward(self, p: &[f64], x: &[f64], h: &[f64], out: &mut [f64]) {
        for j in 0..self.hidden {
            let (_, z, _, n) = self.unit(p, x, h, j);
            out[j] = (1.0 - z) * n + z * h[j];
        }
    }

    /// h' from h on input x, with what the derivatives need.
    pub fn forward_tape(self, p: &[f64], x: &[f64], h: &[f64]) -> CellTape {
        let hd = self.hidden;
        let mut t = CellTape {
            x: x.to_vec(),
            h: h.to_vec(),
            r: vec![0.0; hd],
            z: vec![0.0; hd],
            n: vec![0.0; hd],
            g: vec![0.0; hd],
            out: vec![0.0; hd],
        };
        for j in 0..hd {
            let (r, z, g, n) = self.unit(p, x, h, j);
            (t.r[j], t.z[j], t.g[j], t.n[j]) = (r, z, g, n);
            t.out[j] = (1.0 - z) * n + z * h[j];
        }
        t
    }

    /// Reverse mode: given `g_out` = ∂L/∂h', adds ∂L/∂θ to `grad` (the cell's layout),
    /// ∂L/∂h to `g_h` and, when asked, ∂L/∂x to `g_x`.
    pub fn backward(
        self,
        p: &[f64],
        t: &CellTape,
        g_out: &[f64],
        grad: &mut [f64],
        g_h: &mut [f64],
        mut g_x: Option<&mut [f64]>,
    ) {
        let (hd, id) = (self.hidden, self.n_in);
        let [_, ou, ob, obh] = self.offsets();
        for j in 0..hd {
            let (r, z, n) = (t.r[j], t.z[j], t.n[j]);
            // h' = (1 − z) n + z h
            let d_z = g_out[j] * (t.h[j] - n);
            let d_n = g_out[j] * (1.0 - z);
            g_h[j] += g_out[j] * z;
            let d_an = d_n * (1.0 - n * n);
            let d_r = d_an * t.g[j];
            let d_g = d_an * r;
            let d_az = d_z * z * (1.0 - z);
            let d_ar = d_r * r * (1.0 - r);
            for (gate, da) in [(R, d_ar), (Z, d_az), (N, d_an)] {
                let row = gate * hd + j;
                axpy(&mut grad[row * id..(row + 1) * id], da, &t.x);
                if let Some(g_x) = g_x.as_deref_mut() {
                    axpy(g_x, da, self.w_row(p, gate, j));
                }
                grad[ob + row] += da;
            }
            for (gate, da) in [(R, d_ar), (Z, d_az), (N, d_g)] {
                let row = gate * hd + j;
                axpy(&mut grad[ou + row * hd..ou + (row + 1) * hd], da, &t.h);
                axpy(g_h, da, self.u_row(p, gate, j));
            }
            grad[obh + j] += d_g;
        }
    }

    /// Forward mode with x held fixed: the tangent ḣ' of h' along a parameter tangent `v` (the
    /// cell's layout) and the tangent `h_dot` of h, into `out_dot`.
    pub fn jvp(self, p: &[f64], t: &CellTape, v: &[f64], h_dot: &[f64], out_dot: &mut [f64]) {
        let hd = self.hidden;
        let [_, _, ob, obh] = self.offsets();
        // ȧ = V_W x + V_U h + U ḣ + v_b of a gate's pre-activation (U ḣ and V_U h without W).
        let dot_u = |gate: usize, j: usize| {
            dot(self.u_row(v, gate, j), &t.h) + dot(self.u_row(p, gate, j), h_dot)
        };
        for j in 0..hd {
            let pre_dot = |gate: usize| v[ob + gate * hd + j] + dot(self.w_row(v, gate, j), &t.x);
            let (r, z, n) = (t.r[j], t.z[j], t.n[j]);
            let r_dot = r * (1.0 - r) * (pre_dot(R) + dot_u(R, j));
            let z_dot = z * (1.0 - z) * (pre_dot(Z) + dot_u(Z, j));
            let g_dot = v[obh + j] + dot_u(N, j);
            let n_dot = (1.0 - n * n) * (pre_dot(N) + r_dot * t.g[j] + r * g_dot);
            out_dot[j] = (1.0 - z) * n_dot + z_dot * (t.h[j] - n) + z * h_dot[j];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(rng: &mut ChaCha8Rng, n: usize) -> Vec<f64> {
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// A cell of 3 inputs and 9 units (more than the 8 lanes of `dot`, and a remainder).
    fn setup(seed: u64) -> (GruCell, Vec<f64>, Vec<f64>, Vec<f64>, ChaCha8Rng) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let c = GruCell { n_in: 3, hidden: 9 };
        let p = random(&mut rng, c.len());
        let x = random(&mut rng, c.n_in);
        let h = random(&mut rng, c.hidden);
        (c, p, x, h, rng)
    }

    #[test]
    fn the_cell_is_the_equations_and_both_forward_passes_agree_to_the_bit() {
        let (c, p, x, h, _) = setup(1);
        let t = c.forward_tape(&p, &x, &h);
        let mut out = vec![0.0; c.hidden];
        c.forward(&p, &x, &h, &mut out);
        assert_eq!(out, t.out);
        // Unit 4 by the equations, with plain sums.
        let (hd, ni, j) = (c.hidden, c.n_in, 4);
        let w = |g: usize, i: usize| p[(g * hd + j) * ni + i];
        let u = |g: usize, k: usize| p[3 * hd * ni + (g * hd + j) * hd + k];
        let b = |g: usize| p[3 * hd * (ni + hd) + g * hd + j];
        let pre = |g: usize| {
            b(g) + (0..ni).map(|i| w(g, i) * x[i]).sum::<f64>()
                + (0..hd).map(|k| u(g, k) * h[k]).sum::<f64>()
        };
        let (r, z) = (sigmoid(pre(0)), sigmoid(pre(1)));
        let g = p[3 * hd * (ni + hd) + 3 * hd + j] + (0..hd).map(|k| u(2, k) * h[k]).sum::<f64>();
        let n = (b(2) + (0..ni).map(|i| w(2, i) * x[i]).sum::<f64>() + r * g).tanh();
        let want = (1.0 - z) * n + z * h[j];
        assert!((t.out[j] - want).abs() < 1e-14, "{} vs {want}", t.out[j]);
    }

    /// L = cᵀh' for a random c: the reverse-mode gradient in θ, h and x against central
    /// finite differences, and the forward-mode tangent against the same gradient (vᵀ∇ = cᵀJv).
    #[test]
    fn both_derivatives_match_finite_differences() {
        let (cell, p, x, h, mut rng) = setup(2);
        let c = random(&mut rng, cell.hidden);
        let loss = |p: &[f64], x: &[f64], h: &[f64]| {
            let mut out = vec![0.0; cell.hidden];
            cell.forward(p, x, h, &mut out);
            dot(&c, &out)
        };
        let t = cell.forward_tape(&p, &x, &h);
        let (mut grad, mut g_h, mut g_x) = (
            vec![0.0; cell.len()],
            vec![0.0; cell.hidden],
            vec![0.0; cell.n_in],
        );
        cell.backward(&p, &t, &c, &mut grad, &mut g_h, Some(&mut g_x));
        let eps = 1e-6;
        let fd = |f: &dyn Fn(f64) -> f64| (f(eps) - f(-eps)) / (2.0 * eps);
        for i in 0..cell.len() {
            let d = fd(&|e| {
                let mut q = p.clone();
                q[i] += e;
                loss(&q, &x, &h)
            });
            assert!((d - grad[i]).abs() < 1e-8, "θ[{i}]: {d} vs {}", grad[i]);
        }
        for k in 0..cell.hidden {
            let d = fd(&|e| {
                let mut g = h.clone();
                g[k] += e;
                loss(&p, &x, &g)
            });
            assert!((d - g_h[k]).abs() < 1e-8, "h[{k}]: {d} vs {}", g_h[k]);
        }
        for i in 0..cell.n_in {
            let d = fd(&|e| {
                let mut y = x.clone();
                y[i] += e;
                loss(&p, &y, &h)
            });
            assert!((d - g_x[i]).abs() < 1e-8, "x[{i}]: {d} vs {}", g_x[i]);
        }
        // Forward mode: cᵀ(∂h'/∂θ v + ∂h'/∂h ḣ) = ∇_θ·v + ∇_h·ḣ.
        let v = random(&mut rng, cell.len());
        let h_dot = random(&mut rng, cell.hidden);
        let mut out_dot = vec![0.0; cell.hidden];
        cell.jvp(&p, &t, &v, &h_dot, &mut out_dot);
        let lhs = dot(&c, &out_dot);
        let rhs = dot(&grad, &v) + dot(&g_h, &h_dot);
        assert!(
            (lhs - rhs).abs() < 1e-12 * (1.0 + rhs.abs()),
            "{lhs} vs {rhs}"
        );
    }
}
