//! JPEG/PNG decoding, EXIF orientation and preprocessing on arbitrary bytes.
#![no_main]

libfuzzer_sys::fuzz_target!(
    // libfuzzer-sys's panic hook aborts even on a panic the service catches (the png
    // crate's, turned into "undecodable"): back to the default hook; a panic that
    // escapes still aborts, in libfuzzer-sys's own catch_unwind.
    init: drop(std::panic::take_hook()),
    |data: &[u8]| effloc::harness::decode_and_preprocess(data)
);
