//! The PSCM filter, `q_{t+1} = f(q_t, a_t, o_t)`: kernel Bayes rule on the extended state
//! (docs/algorithm.md §5). "step(q, a_t, o_t)" means "did a_t, then saw o_t".

use crate::fixed::Quantised;
use crate::linalg::{add_rows, cholesky_in_place, cholesky_solve_in_place, mat_mul_bt};
use crate::linear::{model_history_len, push};
use crate::real::first_non_finite;
use crate::{Error, ModelRef, Real, Storage};

/// State capacity of the host reference: the largest `p` (and feature dimension) it takes.
/// Host only (feature `host`): firmware names its own capacities in [`State`].
#[cfg(feature = "host")]
pub const HOST_STATE_CAPACITY: usize = 64;

/// Scratch capacity of the host reference: enough for every model with dimensions ≤ 64.
#[cfg(feature = "host")]
pub const HOST_SCRATCH_CAPACITY: usize = 3 * 64 * 64 + 6 * 64;

/// History capacity of the host reference: a linear path of `L·(d_o + d_a)` ≤ 4096 elements
/// (L = 20 lags of 204 observation and action coordinates).
#[cfg(feature = "host")]
pub const HOST_HISTORY_CAPACITY: usize = 4096;

/// The filter state on the host: capacities for every model the trainer makes.
#[cfg(feature = "host")]
pub type HostState = State<f64, HOST_STATE_CAPACITY, HOST_SCRATCH_CAPACITY, HOST_HISTORY_CAPACITY>;

/// The predictive state `q_t`, the linear path's history and the scratch one step needs, in
/// fixed-capacity arrays (`Copy`, no heap): `P` bounds `p` and every feature dimension, `W`
/// the step's scratch, `H` the history of a linear path ([`crate::linear`]; `L·(d_o + d_a)`
/// elements, 0 — the default — for a model without one).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct State<S, const P: usize, const W: usize, const H: usize = 0> {
    q: [S; P],
    len: usize,
    history: [S; H],
    scratch: [S; W],
}

impl<S: Real, const P: usize, const W: usize, const H: usize> State<S, P, W, H> {
    /// The model's initial state `q_0` (and a history of zeros, the training mean); errors if
    /// the model exceeds the capacities `P`, `W`, `H`.
    pub fn initial(model: &ModelRef<'_>) -> Result<Self, Error> {
        Self::check_capacity(model)?;
        let d = model.dims();
        let mut s = State {
            q: [S::ZERO; P],
            len: d.p,
            history: [S::ZERO; H],
            scratch: [S::ZERO; W],
        };
        for (i, q) in s.q.iter_mut().take(d.p).enumerate() {
            *q = model.parts.q0.get(i);
        }
        if let Some(index) = first_non_finite(&s.q[..d.p]) {
            return Err(Error::NonFinite { input: "q0", index });
        }
        Ok(s)
    }

    /// Errors naming the first dimension of `model` that exceeds the capacities.
    pub fn check_capacity(model: &ModelRef<'_>) -> Result<(), Error> {
        let d = model.dims();
        // The state and feature dimensions (all but d_o, d_a and k) live in P-vectors.
        for &(what, needed) in &d.named()[3..] {
            if needed > P {
                return Err(Error::Capacity {
                    what,
                    needed,
                    available: P,
                });
            }
        }
        let needed = model.step_scratch();
        if needed > W {
            return Err(Error::Capacity {
                what: "step scratch",
                needed,
                available: W,
            });
        }
        let needed = model_history_len(model);
        if needed > H {
            return Err(Error::Capacity {
                what: "linear path history",
                needed,
                available: H,
            });
        }
        Ok(())
    }

    /// Replaces `q` (length `p` of the model the state was made for); errors if `q` has
    /// another length or is not finite, leaving the state unchanged.
    pub fn set(&mut self, q: &[S]) -> Result<(), Error> {
        if q.len() != self.len {
            return Err(Error::InputLength {
                input: "state",
                expected: self.len,
                found: q.len(),
            });
        }
        if let Some(index) = first_non_finite(q) {
            return Err(Error::NonFinite {
                input: "state",
                index,
            });
        }
        self.q[..q.len()].copy_from_slice(q);
        Ok(())
    }

    /// The state vector `q` (length `p`).
    pub fn as_slice(&self) -> &[S] {
        &self.q[..self.len]
    }

    /// The linear path's history of `model` (the model the state was made for): standardised
    /// pairs `[z(o), z(a)]` oldest first, `L·(d_o + d_a)` elements (empty without a linear
    /// path, or if `model` needs more than the capacity `H`).
    pub fn history(&self, model: &ModelRef<'_>) -> &[S] {
        self.history.get(..model_history_len(model)).unwrap_or(&[])
    }
}

/// Checks an input vector's length and finiteness (`input` names it in the error): what
/// [`step`] checks of its action and observation.
#[doc(hidden)]
pub fn check_input<S: Real>(input: &'static str, x: &[S], expected: usize) -> Result<(), Error> {
    if x.len() != expected {
        return Err(Error::InputLength {
            input,
            expected,
            found: x.len(),
        });
    }
    match first_non_finite(x) {
        Some(index) => Err(Error::NonFinite { input, index }),
        None => Ok(()),
    }
}

/// Splits `n` elements off the front of `buf`.
#[inline]
fn take<'b, S>(buf: &mut &'b mut [S], n: usize) -> &'b mut [S] {
    let (head, tail) = core::mem::take(buf).split_at_mut(n);
    *buf = tail;
    head
}

#[inline]
fn zero<S: Real>(x: &mut [S]) {
    x.iter_mut().for_each(|v| *v = S::ZERO);
}

/// One filter update `q ← f(q, a_t, o_t)` (docs/algorithm.md §5), in the precision `S`:
/// the features φa = φ_a(a_t), φo = φ_o(o_t), then [`step_features`]'s update.
///
/// On any error (bad input, singular solve, non-finite result) `q` is left exactly as it was.
pub fn step<S: Real, const P: usize, const W: usize, const H: usize>(
    model: &ModelRef<'_>,
    state: &mut State<S, P, W, H>,
    action: &[S],
    obs: &[S],
) -> Result<(), Error> {
    step_probed(model, state, action, obs, &mut |_| {})
}

/// The parts of a filter step, in the order [`step_probed`] reports their ends (the
/// bilinear filter reports all five, the middle three empty and its update as `NewState`).
#[doc(hidden)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// φa = φ_a(a_t) and φo = φ_o(o_t).
    Features = 0,
    /// §5 steps 1–2: C_ξ = mat(W_exᵀq), B and C = C_ξ·B.
    ExtendedState = 1,
    /// §5 step 3: c = mat(W_ooᵀq)·φa and C_oo = mat(U_oo·c).
    Covariance = 2,
    /// §5 step 4: G = C_ooᵀC_oo + λI, C_ooᵀφo and the Cholesky solve.
    Solve = 3,
    /// §5 steps 5–6: A and q_{t+1} = U_stᵀ vec(A·C).
    NewState = 4,
}

/// [`step`], calling `probe(phase)` as each [`Phase`] ends: a firmware that counts cycles
/// per part of the step (the QEMU conformance firmware) reads its timer there. The same
/// arithmetic and bits as [`step`], which is this with a probe that does nothing; the probe
/// is a `dyn` call (five a step), so the step's code exists once however many probes a
/// firmware uses.
#[doc(hidden)]
pub fn step_probed<S: Real, const P: usize, const W: usize, const H: usize>(
    model: &ModelRef<'_>,
    state: &mut State<S, P, W, H>,
    action: &[S],
    obs: &[S],
    probe: &mut dyn FnMut(Phase),
) -> Result<(), Error> {
    let d = model.dims();
    let m = &model.parts;
    check_input("action", action, d.d_a)?;
    check_input("observation", obs, d.d_o)?;
    check_state(model, state)?;
    let State {
        q: q_store,
        scratch,
        history,
        ..
    } = state;
    let mut buf = &mut scratch[..model.step_scratch()];
    let phi_a = take(&mut buf, d.p_a);
    let phi_o = take(&mut buf, d.p_o);
    // φa = φ_a(a_t), φo = φ_o(o_t)
    m.act_map.apply(action, phi_a);
    m.obs_map.apply(obs, phi_o);
    probe(Phase::Features);
    match &m.bilinear {
        None => update(model, q_store, buf, phi_a, phi_o, probe)?,
        Some(b) => {
            // Kernel Bayes rule's three middle phases are empty here: the whole update is
            // the new state's.
            probe(Phase::ExtendedState);
            probe(Phase::Covariance);
            probe(Phase::Solve);
            b.update(&d, q_store, buf, phi_a, phi_o)?;
            probe(Phase::NewState);
        }
    }
    // The linear path's history takes the pair only once the update has succeeded.
    if let Some(history) = history.get_mut(..model_history_len(model)) {
        push(model, history, action, obs);
    }
    Ok(())
}

/// The filter update of [`step`] from features the caller has already computed,
/// `phi_a = φ_a(a_t)` (length `p_a`) and `phi_o = φ_o(o_t)` (length `p_o`), with the
/// model's own maps: the same bits as [`step`] on `(a_t, o_t)`. A host that keeps the
/// features of what it filtered (RPSP's PSCM update re-reads them) computes them once.
///
/// On any error `q` is left exactly as it was. A model with a linear path needs the raw
/// action and observation for its history: it is [`Error::NeedsRawInputs`] here (use
/// [`step`]).
pub fn step_features<S: Real, const P: usize, const W: usize, const H: usize>(
    model: &ModelRef<'_>,
    state: &mut State<S, P, W, H>,
    phi_a: &[S],
    phi_o: &[S],
) -> Result<(), Error> {
    let d = model.dims();
    if model.parts.linear.is_some() {
        return Err(Error::NeedsRawInputs);
    }
    check_input("action features", phi_a, d.p_a)?;
    check_input("observation features", phi_o, d.p_o)?;
    check_state(model, state)?;
    let State {
        q: q_store,
        scratch,
        ..
    } = state;
    let buf = &mut scratch[d.p_a + d.p_o..model.step_scratch()];
    match &model.parts.bilinear {
        None => update(model, q_store, buf, phi_a, phi_o, &mut |_| {}),
        Some(b) => b.update(&d, q_store, buf, phi_a, phi_o),
    }
}

/// `g[i·n + j] = Σ_r c[r·n + i]·c[r·n + j]` for j ≤ i (G = CᵀC's lower triangle; the rest of
/// `g` is left) and `v[i] = Σ_r c[r·n + i]·f[r]` (Cᵀf), every sum over r = 0..n in order from
/// zero. Four j at a time hold their sums in registers across the rows, so a row's setup is
/// paid once per four products, not per row of the triangle.
fn gram_lower<S: Real>(c: &[S], f: &[S], n: usize, g: &mut [S], v: &mut [S]) {
    let rows = || c.chunks_exact(n.max(1)).take(n);
    for i in 0..n.min(v.len()) {
        let mut j = 0;
        while j + 4 <= i + 1 {
            let mut s = [S::ZERO; 4];
            for row in rows() {
                let (ci, r) = (row[i], &row[j..j + 4]);
                s[0] += ci * r[0];
                s[1] += ci * r[1];
                s[2] += ci * r[2];
                s[3] += ci * r[3];
            }
            g[i * n + j..i * n + j + 4].copy_from_slice(&s);
            j += 4;
        }
        for j in j..=i {
            let mut s = S::ZERO;
            for row in rows() {
                s += row[i] * row[j];
            }
            g[i * n + j] = s;
        }
        let mut s = S::ZERO;
        for (row, &fr) in rows().zip(f) {
            s += row[i] * fr;
        }
        v[i] = s;
    }
}

/// The integer path's `C = C_ξ·B` (a Q15 model, [`crate::fixed`]): `Bᵀ` quantised by rows
/// once, each row of `C_ξ` one block, every dot in integers. False (nothing written) when the
/// operands do not fit [`Quantised`] or are not finite: the float product runs instead.
#[inline(never)]
fn fixed_mat_mul_bt<S: Real>(
    c_xi: &[S],
    b_t: &[S],
    c: &mut [S],
    p_xo: usize,
    p_xa: usize,
    p_fa: usize,
) -> bool {
    let mut bq = Quantised::new();
    if !bq.fill_by_rows(b_t, p_fa, p_xa) {
        return false;
    }
    for (a_row, c_row) in c_xi
        .chunks_exact(p_xa.max(1))
        .zip(c.chunks_exact_mut(p_fa.max(1)))
        .take(p_xo)
    {
        bq.dots_with_rows(a_row, c_row);
    }
    true
}

/// The integer path's `G = C_ooᵀC_oo` (lower triangle) and `v = C_ooᵀφo`: `C_oo` quantised by
/// columns, `φo` one block. False as for [`fixed_mat_mul_bt`].
#[inline(never)]
fn fixed_gram_lower<S: Real>(c_oo: &[S], phi_o: &[S], n: usize, g: &mut [S], v: &mut [S]) -> bool {
    let mut cq = Quantised::new();
    if !cq.fill_by_columns(c_oo, n, n) {
        return false;
    }
    cq.gram_lower(g);
    cq.combine_rows(phi_o, v);
    true
}

/// The integer path's `q' = U_stᵀ vec(A·C)`: `C` quantised by columns once, each row of `A`
/// one block, each row of `A·C` then through `U_st`'s integer kernel. False as for
/// [`fixed_mat_mul_bt`] (with `q'` untouched).
#[inline(never)]
fn fixed_new_state<S: Real>(
    model: &ModelRef<'_>,
    a_op: &[S],
    c: &[S],
    ac_row: &mut [S],
    q_next: &mut [S],
) -> bool {
    let d = model.dims();
    let mut cq = Quantised::new();
    if !cq.fill_by_columns(c, d.p_xo, d.p_fa) {
        return false;
    }
    for (i, a_row) in a_op.chunks_exact(d.p_xo.max(1)).take(d.p_fo).enumerate() {
        cq.combine_rows(a_row, ac_row);
        model.parts.u_st.axpy_rows(i * d.p_fa, ac_row, q_next);
    }
    true
}

/// Errors unless `state` was made for `model` and `model` fits its capacities.
fn check_state<S: Real, const P: usize, const W: usize, const H: usize>(
    model: &ModelRef<'_>,
    state: &State<S, P, W, H>,
) -> Result<(), Error> {
    let p = model.dims().p;
    if state.len != p {
        return Err(Error::InputLength {
            input: "state",
            expected: p,
            found: state.len,
        });
    }
    State::<S, P, W, H>::check_capacity(model)
}

/// Steps 1–6 of §5 on `q_store[..p]` given φa and φo; `scratch` holds the three regions and
/// the vectors c, v, one row of A·C and q' (`step_scratch() − p_a − p_o` elements).
fn update<S: Real>(
    model: &ModelRef<'_>,
    q_store: &mut [S],
    scratch: &mut [S],
    phi_a: &[S],
    phi_o: &[S],
    probe: &mut dyn FnMut(Phase),
) -> Result<(), Error> {
    let d = model.dims();
    let m = &model.parts;
    let q = &q_store[..d.p];
    let [r1, r2, r3] = d.step_regions();
    let mut buf = scratch;
    let (reg1, reg2, c) = (take(&mut buf, r1), take(&mut buf, r2), take(&mut buf, r3));
    let c_vec = take(&mut buf, d.p_oo);
    let v = take(&mut buf, d.p_o);
    let ac_row = take(&mut buf, d.p_fa);
    let q_next = take(&mut buf, d.p);

    // 1. C_ξ = mat(W_exᵀq) ∈ R^{p_ξo×p_ξa}                                      [R1]
    let c_xi = &mut reg1[..d.p_xo * d.p_xa];
    zero(c_xi);
    m.w_ex.axpy_rows(0, q, c_xi);

    // 2. B[e, j] = Σ_i φa_i·U_ξa[(i, j), e] ∈ R^{p_ξa×p_fa}, kept transposed:
    //    Bᵀ[j, :] = Σ_i φa_i·U_ξa[(i, j), :]                                      [R2]
    let b_t = &mut reg2[..d.p_fa * d.p_xa];
    zero(b_t);
    match m.u_xa.reshaped(d.p_a, d.p_fa * d.p_xa) {
        //  U_ξa read as p_a rows of p_fa·p_xa (the rows (i, j) of each i side by side):
        //  Bᵀ = Σ_i φa_i·U_ξa[i, :] in one block, each sum over i in the same order.
        Some(flat) => flat.axpy_rows(0, phi_a, b_t),
        //  With row scales: row j of Bᵀ takes the rows j, j + p_fa, … of U_ξa.
        None => {
            for (j, bj) in b_t.chunks_exact_mut(d.p_xa.max(1)).enumerate() {
                m.u_xa.axpy_rows_strided(j, d.p_fa, phi_a, bj);
            }
        }
    }
    //    C = C_ξ·B ∈ R^{p_ξo×p_fa}: C[r, j] = C_ξ[r, :]·Bᵀ[j, :]                     [R3]
    let integer = matches!(m.w_ex.storage, Storage::Q15 { .. });
    if !(integer && fixed_mat_mul_bt(c_xi, b_t, c, d.p_xo, d.p_xa, d.p_fa)) {
        mat_mul_bt(c_xi, b_t, c, d.p_xo, d.p_xa, d.p_fa)?;
    }
    probe(Phase::ExtendedState);

    // 3. c = mat(W_ooᵀq)·φa ∈ R^{p_oo}: w = W_ooᵀq ∈ R^{p_oo·p_a} in one block of long rows
    //    (R1 is free until C_oo), then c_r = w[(r, :)]·φa.
    zero(c_vec);
    match reg1.get_mut(..d.p_oo.saturating_mul(d.p_a)) {
        Some(w) if d.p_a > 0 => {
            zero(w);
            m.w_oo.axpy_rows(0, q, w);
            for (cr, wr) in c_vec.iter_mut().zip(w.chunks_exact(d.p_a)) {
                for (&x, &f) in wr.iter().zip(phi_a) {
                    *cr += x * f;
                }
            }
        }
        //    (R1 shorter than p_oo·p_a: c_r = Σ_s q_s·(W_oo[s, (r, :)]·φa), segment by segment)
        _ => {
            for (s, &qs) in q.iter().enumerate() {
                m.w_oo.dot_segments(s, phi_a, |r, dot| {
                    if let Some(cr) = c_vec.get_mut(r) {
                        *cr += qs * dot;
                    }
                });
            }
        }
    }
    //    C_oo = mat(U_oo·c) ∈ R^{p_o×p_o}                                         [R1]
    let n = d.p_o;
    let c_oo = &mut reg1[..n * n];
    m.u_oo.dot_rows(0, c_vec, c_oo);
    probe(Phase::Covariance);

    // 4. Kernel Bayes rule: v = (C_ooᵀC_oo + λI)⁻¹·C_ooᵀφo                        [R2]
    let g = &mut reg2[..n * n];
    let lambda = S::from_f64(m.lambda);
    //    G = C_ooᵀC_oo + λI and C_ooᵀφo: G[i, j] = Σ_r C_oo[r, i]·C_oo[r, j] for j ≤ i, four
    //    j at a time with their sums in registers over every row r (in order, from 0: the
    //    bits of the textbook sums), then λ on the diagonal; the upper triangle mirrored.
    if !(integer && fixed_gram_lower(c_oo, phi_o, n, g, v)) {
        gram_lower(c_oo, phi_o, n, g, v);
    }
    for i in 0..n {
        g[i * n + i] += lambda;
        for j in 0..i {
            g[j * n + i] = g[i * n + j];
        }
    }
    cholesky_in_place(g, n)?;
    cholesky_solve_in_place(g, n, v)?;
    probe(Phase::Solve);

    // 5. A[i, m] = Σ_j v_j·U_ξo[(i, j), m] ∈ R^{p_fo×p_ξo}                        [R1]
    let a_op = &mut reg1[..d.p_fo * d.p_xo];
    zero(a_op);
    for i in 0..d.p_fo {
        let arow = &mut a_op[i * d.p_xo..(i + 1) * d.p_xo];
        m.u_xo.axpy_rows(i * d.p_o, v, arow);
    }

    // 6. q_{t+1} = U_stᵀ vec(A·C), one row of A·C at a time.
    zero(q_next);
    if !(integer && fixed_new_state(model, a_op, c, ac_row, q_next)) {
        for i in 0..d.p_fo {
            zero(ac_row);
            add_rows(&a_op[i * d.p_xo..(i + 1) * d.p_xo], c, d.p_fa, ac_row);
            m.u_st.axpy_rows(i * d.p_fa, ac_row, q_next);
        }
    }
    probe(Phase::NewState);

    // Optional safety valve: scale q back onto the ball ‖q‖ ≤ clamp.
    if let Some(bound) = m.state_norm_clamp {
        let bound = S::from_f64(bound);
        let mut norm2 = S::ZERO;
        for &x in q_next.iter() {
            norm2 += x * x;
        }
        let norm = norm2.sqrt();
        if norm > bound {
            let f = bound / norm;
            q_next.iter_mut().for_each(|x| *x *= f);
        }
    }
    if first_non_finite(q_next).is_some() {
        return Err(Error::Diverged);
    }
    q_store[..d.p].copy_from_slice(q_next);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blob;

    /// `step_probed` is `step` to the bit, and tells each phase's end once, in order.
    #[test]
    fn a_probed_step_has_the_bits_of_a_step_and_tells_every_phase_in_order() {
        let bytes = include_bytes!("../golden/agent.pscm");
        let model = blob::load(bytes).unwrap();
        let mut plain: State<f32, 16, 1024> = State::initial(&model).unwrap();
        let mut probed = plain;
        let mut seen = [99u8; 8];
        let mut n = 0;
        for t in 0..5 {
            let (a, o) = ([0.3 * t as f32 - 0.5], [0.1 * t as f32]);
            step(&model, &mut plain, &a, &o).unwrap();
            n = 0;
            step_probed(&model, &mut probed, &a, &o, &mut |p| {
                seen[n] = p as u8;
                n += 1;
            })
            .unwrap();
            assert_eq!(plain.as_slice(), probed.as_slice());
        }
        assert_eq!(n, 5);
        assert_eq!(seen[..5], [0, 1, 2, 3, 4]);
    }

    /// `gram_lower` has the bits of the row-by-row sums it replaced (every n through two
    /// blocks and their remainders), in f32 and f64.
    #[test]
    fn the_gram_kernel_has_the_bits_of_the_row_by_row_sums() {
        fn check<S: Real>() {
            for n in 1..=9usize {
                let mut c = [S::ZERO; 81];
                let mut f = [S::ZERO; 9];
                for (k, x) in c.iter_mut().enumerate().take(n * n) {
                    *x = S::from_f64(((k as f64 * 0.731).sin() * 3.0).exp() - 1.5);
                }
                for (k, x) in f.iter_mut().enumerate().take(n) {
                    *x = S::from_f64((k as f64 * 1.37).cos());
                }
                let (mut g, mut v) = ([S::ZERO; 81], [S::ZERO; 9]);
                gram_lower(&c[..n * n], &f[..n], n, &mut g[..n * n], &mut v[..n]);
                // The former loop: a row of C at a time.
                let (mut g0, mut v0) = ([S::ZERO; 81], [S::ZERO; 9]);
                for r in 0..n {
                    for i in 0..n {
                        for j in 0..=i {
                            g0[i * n + j] += c[r * n + i] * c[r * n + j];
                        }
                        v0[i] += c[r * n + i] * f[r];
                    }
                }
                for i in 0..n {
                    for j in 0..=i {
                        assert_eq!(g[i * n + j].to_f64(), g0[i * n + j].to_f64(), "n {n}");
                    }
                    assert_eq!(v[i].to_f64(), v0[i].to_f64(), "n {n}");
                }
            }
        }
        check::<f32>();
        check::<f64>();
    }
}
