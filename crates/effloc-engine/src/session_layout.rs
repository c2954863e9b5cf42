//! How many sessions a model version gets, and where their weights live: the policy,
//! a pure function of the version's precision and the thread settings.
//!
//! Measured per added full-EffLoc scene (BENCHMARKS.md, "What a scene costs"): with a
//! lone-request session beside the workers' one, both reading the weights in place from
//! the optimised model's bytes, fp32 costs 72 MiB and c=1 p50 is ~20 % lower than with
//! the workers' session alone (58 MiB, owning its weights). INT8 gains less from the
//! second session (c=1 5-15 %) and pays more for it: ONNX Runtime's symmetric int8
//! convolutions repack their weights per session without sharing them, so two sessions
//! cost the default INT8 export 65 MiB instead of 45 and the compact one 63 instead of 25-26.

/// A version's sessions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionLayout {
    /// The workers' session and the lone-request one, both over the optimised model's
    /// bytes (one copy of the weights).
    WithLoneRequest,
    /// The workers' session alone, owning its weights (the bytes are dropped).
    WorkersOnly,
}

/// The layout of a version of `precision` (`fp32` or `int8`), given the lone-request
/// session's threads and each worker's: a lone-request session only when it has more
/// threads than a worker, and never for INT8.
pub fn session_layout(precision: &str, lone_request_threads: usize, intra_threads: usize) -> SessionLayout {
    if lone_request_threads > intra_threads && precision != "int8" {
        SessionLayout::WithLoneRequest
    } else {
        SessionLayout::WorkersOnly
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use SessionLayout::*;

    #[test]
    fn fp32_gets_a_lone_request_session_with_more_threads_than_a_worker() {
        assert_eq!(session_layout("fp32", 2, 1), WithLoneRequest);
        assert_eq!(session_layout("fp32", 4, 2), WithLoneRequest);
    }

    #[test]
    fn no_lone_request_session_when_it_would_have_no_more_threads_than_a_worker() {
        assert_eq!(session_layout("fp32", 0, 1), WorkersOnly);
        assert_eq!(session_layout("fp32", 1, 1), WorkersOnly);
        assert_eq!(session_layout("fp32", 2, 2), WorkersOnly);
    }

    #[test]
    fn int8_never_gets_one() {
        assert_eq!(session_layout("int8", 2, 1), WorkersOnly);
        assert_eq!(session_layout("int8", 16, 1), WorkersOnly);
    }
}
