//! `Run` on one ONNX Runtime session from several threads at once.
//!
//! `ort` makes `Session::run` take `&mut self` because some execution providers (CUDA's
//! single stream, DirectML) are not safe to run concurrently. effloc runs only the CPU
//! provider, whose sessions are stateless between runs and for which ONNX Runtime's
//! maintainers document concurrent `Run` as supported (onnxruntime issues #114, #13571,
//! #22967): every run gets its own execution frame, and the arena allocator is locked.
//! So a scene version holds one worker session, run by every inference worker at once,
//! instead of one session (and one copy of its weights) per worker (BENCHMARKS.md "Many
//! scenes"). This module is the one place that calls the C API for that; it owns every
//! pointer it is handed back and releases each on every path.

use std::ffi::{c_char, CStr, CString};
use std::ptr;

use ort::session::Session;
use ort::sys::{OrtStatusPtr, OrtValue};
use ort::value::TensorRef;
use ort::AsPointer;

/// The names a run binds, as C strings made once per session.
pub struct RunNames {
    input: CString,
    outputs: Vec<CString>,
}

impl RunNames {
    /// The names as C strings; a name with a NUL byte cannot be one.
    pub fn new(input: &str, outputs: &[&str]) -> Result<RunNames, String> {
        let c = |name: &str| CString::new(name).map_err(|_| format!("tensor name {name:?} contains a NUL byte"));
        Ok(RunNames { input: c(input)?, outputs: outputs.iter().map(|name| c(name)).collect::<Result<_, _>>()? })
    }
}

/// Releases an ONNX Runtime value when dropped.
struct OwnedValue(*mut OrtValue);

impl Drop for OwnedValue {
    fn drop(&mut self) {
        if !self.0.is_null() {
            // SAFETY: the value came from `Run`'s outputs and is released once, here.
            unsafe { (ort::api().ReleaseValue)(self.0) };
        }
    }
}

/// An error status as text (and the status released); `Ok` for a null status.
fn check(status: OrtStatusPtr) -> Result<(), String> {
    if status.0.is_null() {
        return Ok(());
    }
    // SAFETY: a non-null status is valid until released; the message is copied first.
    unsafe {
        let message = CStr::from_ptr((ort::api().GetErrorMessage)(status.0)).to_string_lossy().into_owned();
        (ort::api().ReleaseStatus)(status.0);
        Err(message)
    }
}

/// The float32 contents of an output tensor, copied out.
fn floats(value: &OwnedValue) -> Result<Vec<f32>, String> {
    let api = ort::api();
    // SAFETY: `value` is a live tensor returned by `Run`; the info is released below,
    // and the data pointer is read for exactly the element count ONNX Runtime reports.
    unsafe {
        let mut info = ptr::null_mut();
        check((api.GetTensorTypeAndShape)(value.0, &mut info))?;
        let mut count = 0usize;
        let counted = check((api.GetTensorShapeElementCount)(info, &mut count));
        (api.ReleaseTensorTypeAndShapeInfo)(info);
        counted?;
        let mut data: *mut std::ffi::c_void = ptr::null_mut();
        check((api.GetTensorMutableData)(value.0, &mut data))?;
        if count == 0 {
            return Ok(Vec::new());
        }
        if data.is_null() {
            return Err("an output tensor has no data".into());
        }
        Ok(std::slice::from_raw_parts(data as *const f32, count).to_vec())
    }
}

/// Runs `session` on one float32 input and returns each named output's values, in the
/// order of `names.outputs`. Takes `&Session`: safe to call from many threads at once
/// for the CPU execution provider (see the module's comment). The caller checks that
/// the outputs are float32 (`ModelSpec` does, when the session is opened).
pub fn run(session: &Session, names: &RunNames, input: &TensorRef<'_, f32>) -> Result<Vec<Vec<f32>>, String> {
    let input_names: [*const c_char; 1] = [names.input.as_ptr()];
    let inputs: [*const OrtValue; 1] = [input.ptr()];
    let output_names: Vec<*const c_char> = names.outputs.iter().map(|n| n.as_ptr()).collect();
    let mut outputs: Vec<*mut OrtValue> = vec![ptr::null_mut(); output_names.len()];
    // SAFETY: every pointer is valid for the call (names and input borrowed, `outputs`
    // sized to `output_names`); `Run` fills `outputs` only on success, and each one it
    // fills is owned by an `OwnedValue` below, on success and failure alike.
    let status = unsafe {
        (ort::api().Run)(
            session.ptr().cast_mut(),
            ptr::null(),
            input_names.as_ptr(),
            inputs.as_ptr(),
            1,
            output_names.as_ptr(),
            output_names.len(),
            outputs.as_mut_ptr(),
        )
    };
    let owned: Vec<OwnedValue> = outputs.into_iter().map(OwnedValue).collect();
    check(status)?;
    owned.iter().map(floats).collect()
}

/// Registers one CPU arena with the ONNX Runtime environment, for every session built
/// with `session.use_env_allocators` = 1: the activations of all scenes then share one
/// arena, sized by how many runs go at once, instead of one arena per scene that each
/// keeps its high-water mark. Call once per environment.
pub(crate) fn register_shared_arena(env: &ort::environment::Environment) -> Result<(), String> {
    let api = ort::api();
    // SAFETY: the memory info and arena config are created, handed to the environment
    // (which copies what it keeps) and released here, whatever the outcome.
    unsafe {
        let mut info = ptr::null_mut();
        check((api.CreateCpuMemoryInfo)(
            ort::sys::OrtAllocatorType::OrtArenaAllocator,
            ort::sys::OrtMemType::OrtMemTypeDefault,
            &mut info,
        ))?;
        let mut config = ptr::null_mut();
        // 0 / -1: ONNX Runtime's defaults (no cap, its extend strategy and chunk sizes).
        if let Err(e) = check((api.CreateArenaCfg)(0, -1, -1, -1, &mut config)) {
            (api.ReleaseMemoryInfo)(info);
            return Err(e);
        }
        let registered = check((api.CreateAndRegisterAllocator)(env.ptr().cast_mut(), info, config));
        (api.ReleaseArenaCfg)(config);
        (api.ReleaseMemoryInfo)(info);
        registered
    }
}
