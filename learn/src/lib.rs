//! The learned models and their training: the reasoner and the actor networks (one file each),
//! the features they read off an observation, the transformer building blocks (differentiable
//! ops only), the demonstration format, the seeded training loop and candle-free inference.

pub mod actor;
pub mod actor_training;
pub mod dataset;
pub mod fast;
pub mod features;
pub mod fused;
pub mod nn;
pub mod reasoner;
pub mod train;

/// Where trained weights live: `assets/models/<name>.{safetensors,json}`.
pub fn models_dir() -> std::path::PathBuf {
    ipc_schema::vocab::assets_dir().join("models")
}

/// Keeps candle's large, short-lived tensor buffers on the heap: glibc serves allocations above
/// its mmap threshold with a fresh mapping each time, and the page faults of mapping and
/// unmapping them cost a third of every training step on this machine (measured: 60 steps in
/// 26 s before, 19 s after).
pub fn keep_tensors_on_the_heap() {
    // SAFETY: mallopt only changes allocator parameters; it is called before the model allocates.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
    }
}
