//! The live engines behind the C handles, and the devices and weight copies that
//! engines share.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock, Weak};

use super::boundary::invalid;
use super::types::{OtdriveEngine, OtdriveOptions};
use crate::engine::{Engine, Output};
use crate::gpu::GpuContext;
use crate::model::gpu::GpuWeights;
use crate::tensor::HostTensor;

/// One engine behind a handle, with the result of its last finished frame and the
/// colour of each frame in flight (for the overlay).
pub(super) struct State {
    pub(super) engine: Engine,
    /// The device copy of the weights, shared with engines of the same file.
    pub(super) _weights: Arc<GpuWeights>,
    pub(super) options: OtdriveOptions,
    pub(super) result: Option<(Output, HostTensor)>,
    pub(super) in_flight: HashMap<u64, HostTensor>,
}

// `options.adapter` is only read during `otdrive_engine_create`.
unsafe impl Send for State {}

pub(super) type Handles = Mutex<(u64, HashMap<u64, Arc<Mutex<State>>>)>;

pub(super) fn handles() -> &'static Handles {
    static H: OnceLock<Handles> = OnceLock::new();
    H.get_or_init(|| Mutex::new((0, HashMap::new())))
}

/// Things engines share while any holds them: the live one under `key`, else one made
/// by `make` and registered (entries whose holders are all gone are dropped first).
type Shared<K, V> = OnceLock<Mutex<HashMap<K, Weak<V>>>>;

fn shared<K: std::hash::Hash + Eq, V>(
    registry: &Shared<K, V>,
    key: K,
    make: impl FnOnce() -> crate::Result<Arc<V>>,
) -> crate::Result<Arc<V>> {
    let mut map = registry.get_or_init(Default::default).lock().unwrap();
    map.retain(|_, w| w.strong_count() > 0);
    if let Some(v) = map.get(&key).and_then(Weak::upgrade) {
        return Ok(v);
    }
    let v = make()?;
    map.insert(key, Arc::downgrade(&v));
    Ok(v)
}

/// The device copies of weight files, shared by the engines of one file on one device:
/// keyed by the device, the file's canonical path, length and modification time.
pub(super) fn shared_weights(
    ctx: &Arc<GpuContext>,
    path: &std::path::Path,
) -> crate::Result<Arc<GpuWeights>> {
    type Key = (
        usize,
        std::path::PathBuf,
        u64,
        Option<std::time::SystemTime>,
    );
    static W: Shared<Key, GpuWeights> = OnceLock::new();
    let meta = std::fs::metadata(path).ok();
    let key = (
        Arc::as_ptr(ctx) as usize,
        std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf()),
        meta.as_ref().map_or(0, |m| m.len()),
        meta.and_then(|m| m.modified().ok()),
    );
    shared(&W, key, || Ok(GpuWeights::new()))
}

/// The devices engines share, by adapter name filter.
pub(super) fn context(filter: Option<String>) -> crate::Result<Arc<GpuContext>> {
    static CTX: Shared<Option<String>, GpuContext> = OnceLock::new();
    let make = || Ok(Arc::new(GpuContext::with_adapter(filter.as_deref())?));
    shared(&CTX, filter.clone(), make)
}

pub(super) fn handle_id(engine: *const OtdriveEngine) -> u64 {
    engine as usize as u64
}

/// The live engine behind `engine`.
pub(super) fn state(engine: *const OtdriveEngine) -> crate::Result<Arc<Mutex<State>>> {
    let id = handle_id(engine);
    if id == 0 {
        return Err(invalid("the engine handle is NULL"));
    }
    let map = handles().lock().unwrap();
    map.1.get(&id).cloned().ok_or_else(|| {
        invalid(format!(
            "engine handle {id} is not live (destroyed, or never created)"
        ))
    })
}

pub(super) fn lock(s: &Mutex<State>) -> std::sync::MutexGuard<'_, State> {
    // A panic inside a call was caught at the boundary; the state is still whole.
    s.lock().unwrap_or_else(|p| p.into_inner())
}
