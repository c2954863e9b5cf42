//! The fuzzers' findings and their seeds, on stable Rust in every test run: every
//! input in fuzz/corpus through the same entry points as the fuzz targets, plus a
//! fixed set of mutations (truncations, flipped bytes, appended junk) of every image
//! fixture. A panic fails the test; see fuzz/Cargo.toml to fuzz further.

use crate::common;

use std::path::{Path, PathBuf};

use effloc::harness::{decode_and_preprocess, model_metadata, request_body};

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.is_file())
        .collect();
    files.sort();
    files
}

fn corpus(target: &str) -> Vec<PathBuf> {
    files(&Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus").join(target))
}

#[test]
fn the_decode_corpus_replays_without_a_panic() {
    let inputs = corpus("decode");
    assert!(inputs.len() >= 10, "the decode corpus is missing");
    for path in inputs {
        decode_and_preprocess(&std::fs::read(&path).unwrap());
    }
}

#[test]
fn the_body_corpus_replays_without_a_panic() {
    let inputs = corpus("body");
    assert!(inputs.len() >= 4, "the body corpus is missing");
    for path in inputs {
        request_body(&std::fs::read(&path).unwrap());
    }
}

/// xorshift64: the same "random" positions in every run.
fn positions(seed: u64, len: usize, count: usize) -> Vec<usize> {
    let mut state = seed | 1;
    (0..count)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % len as u64) as usize
        })
        .collect()
}

#[test]
fn mutated_fixtures_are_refused_or_decoded_never_a_panic() {
    let mut images: Vec<PathBuf> = files(&common::fixtures());
    images.extend(files(&common::fixtures().join("variants")));
    images.retain(|p| matches!(p.extension().and_then(|e| e.to_str()), Some("jpg" | "png")));
    assert!(images.len() >= 15);
    let mut cases = 0;
    for path in images {
        let original = std::fs::read(&path).unwrap();
        let mut mutants = Vec::new();
        for cut in [1, 2, 10, 100, 300, original.len() / 3, original.len() / 2, original.len() - 1] {
            mutants.push(original[..cut.min(original.len())].to_vec());
        }
        for (i, at) in positions(original.len() as u64, original.len(), 24).into_iter().enumerate() {
            let mut flipped = original.clone();
            flipped[at] ^= 1 << (i % 8);
            mutants.push(flipped);
        }
        let mut junk = original.clone();
        junk.extend_from_slice(&[0xFF; 64]);
        mutants.push(junk);
        for mutant in &mutants {
            decode_and_preprocess(mutant);
            let mut body = vec![(cases % 8) as u8];
            body.extend_from_slice(mutant);
            request_body(&body);
            cases += 1;
        }
    }
    println!("{cases} mutated inputs decoded or refused");
}

#[test]
fn the_metadata_corpus_and_its_mutations_replay_without_a_panic() {
    let inputs = corpus("metadata");
    assert!(inputs.len() >= 3, "the metadata corpus is missing");
    let mut cases = 0;
    for path in inputs {
        let original = std::fs::read(&path).unwrap();
        model_metadata(&original);
        // Truncations and flipped bytes anywhere: lengths, counts and headers included.
        for cut in (1..original.len()).step_by(7) {
            model_metadata(&original[..cut]);
            cases += 1;
        }
        for (i, at) in positions(original.len() as u64 ^ 0x5eed, original.len(), 400).into_iter().enumerate() {
            let mut flipped = original.clone();
            flipped[at] ^= 1 << (i % 8);
            model_metadata(&flipped);
            cases += 1;
        }
    }
    println!("{cases} mutated model metadata parsed or refused");
}
