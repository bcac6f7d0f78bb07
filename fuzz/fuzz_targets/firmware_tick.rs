//! Fuzz target `firmware_tick`: [`pscm_tests::fuzz::firmware_tick`] under libFuzzer.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| pscm_tests::fuzz::firmware_tick(data));
