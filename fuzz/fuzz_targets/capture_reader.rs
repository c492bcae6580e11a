//! See handcount_tests::fuzz::capture_reader for the input layout and what is checked.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| handcount_tests::fuzz::capture_reader(data));
