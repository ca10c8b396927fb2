//! Ctrl-C (SIGINT) and SIGTERM.
//!
//! A command that polls [`requested`] (the frame loops, inside a
//! [`cooperative`] scope) stops at the next frame on the first signal; a second
//! signal, or a signal while no such command runs, stops the process at once.
//! Either way every path registered with [`Cleanup`] (temporary files, staging
//! folders) is removed first, so an interrupt never leaves a partial output.
//! While outputs are renamed into place ([`committing`]) signals are only
//! recorded: the renames take milliseconds and must not be cut in half.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, RwLock, RwLockReadGuard};

/// Exit status of a process stopped by a signal (128 + SIGINT), as shells report it.
pub const EXIT_CODE: u8 = 130;

static REQUESTED: AtomicBool = AtomicBool::new(false);
static COOPERATIVE: AtomicUsize = AtomicUsize::new(0);
static COMMITTING: AtomicUsize = AtomicUsize::new(0);
/// Held shared by every file write, exclusively by the handler while it
/// removes the registered paths: no write can recreate them before the exit.
static WRITES: RwLock<()> = RwLock::new(());
/// Registered paths, and whether a folder goes only when empty.
static CLEANUP: Mutex<Vec<(PathBuf, bool)>> = Mutex::new(Vec::new());

/// Installs the handler (once per process; later calls do nothing).
pub fn install() {
    static INSTALLED: AtomicBool = AtomicBool::new(false);
    if INSTALLED.swap(true, Ordering::SeqCst) {
        return;
    }
    // Without a handler (another library installed one first) the default
    // signal action stays: the process stops, temporary files may remain.
    if let Err(e) = ctrlc::set_handler(on_signal) {
        eprintln!(
            "warning: Ctrl-C handler not installed ({e}); an interrupt may leave temporary files"
        );
    }
}

fn on_signal() {
    let first = !REQUESTED.swap(true, Ordering::SeqCst);
    if COMMITTING.load(Ordering::SeqCst) > 0 {
        return;
    }
    if first && COOPERATIVE.load(Ordering::SeqCst) > 0 {
        eprintln!(
            "\ninterrupted: stopping after the current frame; nothing of this run will be kept \
             (interrupt again to stop at once)"
        );
        return;
    }
    // Waits for writes in progress; later ones block until the exit.
    let _no_writes = WRITES.write().unwrap_or_else(|p| p.into_inner());
    remove_registered();
    eprintln!("\ninterrupted: stopped; no partial output was kept");
    std::process::exit(i32::from(EXIT_CODE));
}

/// Held while a file or folder is written (see [`WRITES`]).
pub(crate) fn write_permit() -> RwLockReadGuard<'static, ()> {
    WRITES.read().unwrap_or_else(|p| p.into_inner())
}

/// Whether SIGINT or SIGTERM has arrived.
#[must_use]
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}

fn remove_registered() {
    let paths = match CLEANUP.lock() {
        Ok(p) => p.clone(),
        Err(p) => p.into_inner().clone(),
    };
    for (p, only_if_empty) in paths.iter().rev() {
        if *only_if_empty {
            let _ = std::fs::remove_dir(p);
        } else {
            remove_path(p);
        }
    }
}

/// Removes a file or a folder with its contents; a path already gone is fine.
pub(crate) fn remove_path(p: &Path) {
    let _ = if p.is_dir() {
        std::fs::remove_dir_all(p)
    } else {
        std::fs::remove_file(p)
    };
}

/// A scope counted in one of the counters above; it ends when dropped.
#[must_use = "the scope ends when the guard is dropped"]
pub struct Scope(&'static AtomicUsize);

impl Scope {
    fn enter(counter: &'static AtomicUsize) -> Self {
        counter.fetch_add(1, Ordering::SeqCst);
        Scope(counter)
    }
}

impl Drop for Scope {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// While the scope lives, a signal only sets [`requested`]: the caller polls it.
pub fn cooperative() -> Scope {
    Scope::enter(&COOPERATIVE)
}

/// While the scope lives, signals are recorded but do not stop the process.
pub fn committing() -> Scope {
    Scope::enter(&COMMITTING)
}

/// A path removed if a signal stops the process while the guard is alive.
/// Dropping the guard only unregisters it: the owner removes or keeps the path.
#[must_use = "the path is unregistered when the guard is dropped"]
#[derive(Debug)]
pub struct Cleanup(PathBuf);

impl Cleanup {
    /// Registers `path` (a file, or a folder with all it holds).
    pub fn register(path: &Path) -> Self {
        Self::push(path, false)
    }

    /// Registers a folder that is removed only if it is empty by then.
    pub fn register_if_empty(path: &Path) -> Self {
        Self::push(path, true)
    }

    fn push(path: &Path, only_if_empty: bool) -> Self {
        let mut list = CLEANUP.lock().unwrap_or_else(|p| p.into_inner());
        list.push((path.to_path_buf(), only_if_empty));
        Cleanup(path.to_path_buf())
    }
}

impl Drop for Cleanup {
    fn drop(&mut self) {
        let mut list = CLEANUP.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(i) = list.iter().rposition(|(p, _)| *p == self.0) {
            list.remove(i);
        }
    }
}
