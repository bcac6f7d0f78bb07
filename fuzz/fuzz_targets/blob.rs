//! Fuzz target `blob`: [`pscm_tests::fuzz::blob_then_filter`] under libFuzzer.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| pscm_tests::fuzz::blob_then_filter(data));
