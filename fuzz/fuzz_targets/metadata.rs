//! A model file's metadata (scene index, scene map, calibration) on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| effloc::harness::model_metadata(data));
