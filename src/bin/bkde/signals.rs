//! The process's environment: signals that remove staged outputs, and a runtime directory
//! for Mesa's software Vulkan driver.

/// Blocks SIGINT, SIGTERM and SIGHUP in every thread (call it before any thread starts:
/// they inherit the mask) and waits for them in one thread of its own, which removes the
/// staged outputs and exits with 128 + the signal (0 when the run had already landed,
/// complete, and only the removal of the run it replaced was cut short). No work happens in
/// a signal handler.
pub fn watch_interrupts() {
    #[cfg(unix)]
    // SAFETY: the sigset is initialised by sigemptyset before use; pthread_sigmask and
    // sigwait only read it.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            libc::sigaddset(&mut set, sig);
        }
        if libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
            return;
        }
        let watched = SigSet(set);
        let spawned = std::thread::Builder::new()
            .name("signals".into())
            .spawn(move || {
                let set = watched;
                let mut sig = 0;
                while libc::sigwait(&set.0, &mut sig) != 0 {}
                let found = bkde::report::output::remove_staged();
                let landed: Vec<String> = found
                    .landed
                    .iter()
                    .map(|d| d.display().to_string())
                    .collect();
                match (found.unfinished, landed.is_empty()) {
                    // The run is complete where it belongs: what was interrupted is the
                    // removal of the run it replaced, which is finished here.
                    (0, false) => {
                        eprintln!(
                            "interrupted after the run landed in {}: it is complete",
                            landed.join(", ")
                        );
                        std::process::exit(0);
                    }
                    (_, false) => eprintln!(
                        "interrupted: {} landed, complete; removed the unfinished outputs",
                        landed.join(", ")
                    ),
                    (0, true) => eprintln!("interrupted"),
                    (_, true) => {
                        eprintln!(
                            "interrupted: removed the unfinished outputs; nothing was written"
                        )
                    }
                }
                std::process::exit(128 + sig);
            });
        if spawned.is_err() {
            libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
        }
    }
}

#[cfg(unix)]
struct SigSet(libc::sigset_t);
// SAFETY: a sigset_t is plain data.
#[cfg(unix)]
unsafe impl Send for SigSet {}

/// Mesa's software Vulkan driver complains on stderr (twice) when `XDG_RUNTIME_DIR` is not
/// set; give the process a private one (mode 0700 under the temporary directory) then.
pub fn private_runtime_dir() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_dir()) {
        return;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::{DirBuilderExt, MetadataExt};
        // SAFETY: getuid has no preconditions.
        let uid = unsafe { libc::getuid() };
        let dir = std::env::temp_dir().join(format!("bkde-runtime-{uid}"));
        let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
        if std::fs::metadata(&dir).is_ok_and(|m| m.is_dir() && m.uid() == uid) {
            // Single-threaded still: nothing reads the environment concurrently.
            std::env::set_var("XDG_RUNTIME_DIR", &dir);
        }
    }
}

/// Restores SIGPIPE's default action (Rust ignores it, so a `println!` into a closed pipe
/// panics): `bkde edmd ... | head -1` then ends quietly when `head` has read its line, as
/// other Unix tools do. Outputs are committed before the summary is printed.
pub fn default_sigpipe() {
    #[cfg(unix)]
    // SAFETY: setting a signal's disposition to SIG_DFL touches no memory of ours.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
