//! Cross-crate tests live in `tests/tests/`. This library holds what they share with the
//! fuzz targets of `fuzz/` (the harnesses, [`fuzz`]) and with each other (the benchmark data,
//! [`benchmark`]).

pub mod benchmark;
pub mod fuzz;
