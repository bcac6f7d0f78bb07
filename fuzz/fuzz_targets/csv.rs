//! Fuzz target `csv`: [`pscm_tests::fuzz::csv_loader`] under libFuzzer.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| pscm_tests::fuzz::csv_loader(data));
