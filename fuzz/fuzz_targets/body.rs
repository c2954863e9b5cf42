//! The request body and multipart handling of POST /v1/relocalize on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| effloc::harness::request_body(data));
