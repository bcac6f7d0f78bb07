#![allow(missing_docs)] // criterion_group! generates undocumented functions
//! The core's one plain dense product (`C = C_ξ·B`, [`pscm_core::linalg::mat_mul_bt`]) against
//! nalgebra's `gemm` on views of the same row-major buffers (no allocation), in f32 at the
//! square sizes of the step (p_ξo = p_ξa = p_fa = p): µs and the largest difference.
//! `cargo bench -p pscm-core --bench nalgebra`

use criterion::{Criterion, black_box, criterion_group, criterion_main};
use nalgebra::{DMatrixView, DMatrixViewMut};
use pscm_core::linalg::mat_mul_bt;

/// `C = A·B` by nalgebra: in column-major terms the row-major buffers are Aᵀ, B and Cᵀ, and
/// `Cᵀ = (B_t buffer)ᵀ·(A buffer)`.
fn nalgebra_mul_bt(a: &[f32], b_t: &[f32], c: &mut [f32], m: usize, n: usize, p: usize) {
    let a_t = DMatrixView::from_slice(a, n, m);
    let b = DMatrixView::from_slice(b_t, n, p);
    let mut c_t = DMatrixViewMut::from_slice(c, p, m);
    c_t.gemm_tr(1.0, &b, &a_t, 0.0);
}

fn products(c: &mut Criterion) {
    for p in [10usize, 20, 30] {
        let a: Vec<f32> = (0..p * p).map(|i| (i as f32 * 0.37).sin()).collect();
        let b_t: Vec<f32> = (0..p * p).map(|i| (i as f32 * 0.11).cos()).collect();
        let (mut own, mut nal) = (vec![0.0f32; p * p], vec![0.0f32; p * p]);
        mat_mul_bt(&a, &b_t, &mut own, p, p, p).expect("sizes match");
        nalgebra_mul_bt(&a, &b_t, &mut nal, p, p, p);
        let diff = own
            .iter()
            .zip(&nal)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        println!("p = {p}: largest |core − nalgebra| = {diff:e}");
        let mut g = c.benchmark_group(format!("mat_mul_bt/{p}"));
        g.bench_function("core", |bch| {
            bch.iter(|| mat_mul_bt(black_box(&a), black_box(&b_t), &mut own, p, p, p))
        });
        g.bench_function("nalgebra", |bch| {
            bch.iter(|| nalgebra_mul_bt(black_box(&a), black_box(&b_t), &mut nal, p, p, p))
        });
        g.finish();
    }
}

criterion_group!(benches, products);
criterion_main!(benches);
