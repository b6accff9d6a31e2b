//! The one file that talks to ONNX Runtime (`ort`, the library loaded at run time from
//! `libonnxruntime.so`): loading it once per process, opening a model as a few
//! sessions (one per encoder thread, since a run needs its session to itself), and one
//! run of a float32 tensor. Errors are strings a person can act on.

use crate::sync::Locked;
use ort::environment::Environment;
use ort::session::{builder::GraphOptimizationLevel, Session};
use ort::value::{TensorRef, ValueType};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

/// Where the runtime came from and its environment, or why it could not be loaded
/// (kept for every later call).
static RUNTIME: OnceLock<Result<(PathBuf, Environment), String>> = OnceLock::new();

/// The library to load: `ORT_DYLIB_PATH`, else `libonnxruntime.so` beside the binary.
fn candidates() -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        v.push(PathBuf::from(p));
    }
    if let Some(dir) = std::env::current_exe().ok().and_then(|e| e.parent().map(Path::to_path_buf)) {
        v.push(dir.join(format!("{}onnxruntime{}", std::env::consts::DLL_PREFIX, std::env::consts::DLL_SUFFIX)));
    }
    v
}

/// Loads ONNX Runtime once; later calls return the first answer.
pub fn load() -> Result<&'static Path, &'static str> {
    runtime().map(|(p, _)| p.as_path())
}

fn runtime() -> Result<&'static (PathBuf, Environment), &'static str> {
    let r = RUNTIME.get_or_init(|| {
        let tried = candidates();
        let Some(path) = tried.iter().find(|p| p.is_file()) else {
            let list: Vec<String> = tried.iter().map(|p| p.display().to_string()).collect();
            return Err(format!(
                "ONNX Runtime is not installed (looked for {}): run scripts/install-onnxruntime and start the server with ORT_DYLIB_PATH set to the libonnxruntime.so it prints, or put libonnxruntime.so next to the placedb binary",
                list.join(", ")
            ));
        };
        // The library is checked before ort's own loader sees it: that one panics on failure.
        let env = ort::init_from(path)
            .map_err(|e| format!("cannot load ONNX Runtime from {}: {e}", path.display()))?
            .with_name("placedb")
            .build()
            .map_err(|e| format!("ONNX Runtime from {} would not start: {e}", path.display()))?;
        Ok((path.clone(), env))
    });
    r.as_ref().map_err(String::as_str)
}

/// A model opened as `copies` sessions; [`Model::run`] takes the caller's own.
pub struct Model {
    sessions: Vec<Mutex<Session>>,
    /// The model's inputs and outputs as "name: type", for error messages.
    pub inputs: Vec<(String, Vec<i64>)>,
    pub outputs: Vec<(String, Vec<i64>)>,
}

fn describe(name: &str, t: &ValueType) -> (String, Vec<i64>) {
    match t {
        ValueType::Tensor { shape, .. } => (name.to_string(), shape.to_vec()),
        _ => (name.to_string(), Vec::new()),
    }
}

/// Whether an outlet is a float32 tensor.
fn is_f32(t: &ValueType) -> bool {
    matches!(t, ValueType::Tensor { ty: ort::value::TensorElementType::Float32, .. })
}

impl Model {
    /// Opens `path`; `intra_threads` threads per run.
    pub fn open(path: &Path, copies: usize, intra_threads: usize) -> Result<Model, String> {
        let (_, env) = runtime().map_err(str::to_string)?;
        let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        let open = || -> Result<Session, String> {
            let fail = |e: ort::Error<_>| format!("ONNX Runtime refused {}: {}", path.display(), e.message());
            Session::builder(env)
                .map_err(|e| format!("ONNX Runtime: {e}"))?
                .with_optimization_level(GraphOptimizationLevel::Level3)
                .map_err(fail)?
                .with_intra_threads(intra_threads.max(1))
                .map_err(fail)?
                .with_inter_threads(1)
                .map_err(fail)?
                .commit_from_memory(&bytes)
                .map_err(|e| format!("ONNX Runtime refused {}: {}", path.display(), e.message()))
        };
        let sessions = (0..copies.max(1)).map(|_| open().map(Mutex::new)).collect::<Result<Vec<_>, _>>()?;
        let first = sessions[0].locked();
        let inputs = first.inputs().iter().map(|o| describe(o.name(), o.dtype())).collect();
        let outputs = first.outputs().iter().map(|o| describe(o.name(), o.dtype())).collect();
        let float_inputs = first.inputs().iter().all(|o| is_f32(o.dtype()));
        drop(first);
        if !float_inputs {
            return Err(format!("{} has inputs that are not float32 tensors", path.display()));
        }
        Ok(Model { sessions, inputs, outputs })
    }

    /// Runs the model on `data` of `shape` fed to `input`; the `output` tensor's shape and values.
    pub fn run(
        &self,
        slot: usize,
        input: &str,
        shape: [usize; 4],
        data: &[f32],
        output: &str,
    ) -> Result<(Vec<usize>, Vec<f32>), String> {
        let mut session = self.sessions[slot % self.sessions.len()].locked();
        let tensor = TensorRef::from_array_view((shape, data)).map_err(|e| format!("input tensor: {e}"))?;
        let outputs = session.run(ort::inputs![input => tensor]).map_err(|e| format!("the model failed: {e}"))?;
        let value = outputs.get(output).ok_or_else(|| format!("the model gave no output {output:?}"))?;
        let (shape, values) =
            value.try_extract_tensor::<f32>().map_err(|e| format!("output {output:?} is not a float32 tensor: {e}"))?;
        Ok((shape.iter().map(|d| *d as usize).collect(), values.to_vec()))
    }
}
