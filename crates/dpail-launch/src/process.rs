//! One child process: how to start it (again), and how to stop it.

use std::ffi::OsString;
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::LaunchError;

/// Everything needed to start a child, kept so that a slot can be restarted with the same
/// command. Its stdout and stderr are appended to `log`, so restarts add to one file.
#[derive(Clone, Debug)]
pub struct ProcessSpec {
    /// How messages and errors name it: `learner`, `actor 2`, `eval`.
    pub name: String,
    pub program: PathBuf,
    pub args: Vec<OsString>,
    pub log: PathBuf,
    /// nice(2) increment applied in the child before exec (evaluations run at 10, so they do
    /// not slow the learner and actors they measure).
    pub nice: i32,
}

impl ProcessSpec {
    pub fn new(
        name: impl Into<String>,
        program: impl Into<PathBuf>,
        log: impl Into<PathBuf>,
    ) -> Self {
        Self {
            name: name.into(),
            program: program.into(),
            args: Vec::new(),
            log: log.into(),
            nice: 0,
        }
    }

    pub fn arg(mut self, a: impl Into<OsString>) -> Self {
        self.args.push(a.into());
        self
    }

    pub fn args<I, S>(mut self, args: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: Into<OsString>,
    {
        self.args.extend(args.into_iter().map(Into::into));
        self
    }

    pub fn nice(mut self, increment: i32) -> Self {
        self.nice = increment;
        self
    }

    pub fn spawn(&self) -> Result<Child, LaunchError> {
        let log_err = |source| LaunchError::Log {
            name: self.name.clone(),
            path: self.log.clone(),
            source,
        };
        let out = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log)
            .map_err(log_err)?;
        let err = out.try_clone().map_err(log_err)?;
        let mut c = Command::new(&self.program);
        c.args(&self.args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err);
        use std::os::unix::process::CommandExt;
        let inc = self.nice;
        // SAFETY: getpid(2) here, then prctl(2), getppid(2) and nice(2) in the child between
        // fork and exec; they touch no memory of the parent and allocate nothing.
        let parent = unsafe { libc::getpid() };
        unsafe {
            c.pre_exec(move || {
                // A supervisor killed outright (SIGKILL, OOM) must not leave its learner and
                // actors running: they would hold the run folder and its shared memory against
                // the `--resume` that follows. The child gets SIGTERM (it checkpoints and
                // exits) when the thread that started it dies, and a supervisor gone before
                // this point is seen by its parent pid having changed. Every spawn happens
                // on the supervisor's main thread, which lives as long as it does.
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                if libc::getppid() != parent {
                    return Err(std::io::Error::other("the supervisor exited"));
                }
                if inc != 0 {
                    libc::nice(inc);
                }
                Ok(())
            });
        }
        c.spawn().map_err(|source| LaunchError::Spawn {
            name: self.name.clone(),
            program: self.program.clone(),
            source,
        })
    }
}

/// Sends SIGTERM (the processes of a run checkpoint and exit on it).
pub fn terminate(child: &Child) {
    // SAFETY: kill(2) on the pid of a child this process started and has not reaped, so the
    // pid cannot have been reused.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
}

/// Waits up to `grace` for the child to exit; whether it did.
pub fn wait_for_exit(child: &mut Child, grace: Duration) -> bool {
    let end = Instant::now() + grace;
    loop {
        if let Ok(Some(_)) = child.try_wait() {
            return true;
        }
        if Instant::now() >= end {
            return false;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits up to `grace` for the child to exit, then kills it. Returns whether it exited by
/// itself.
pub fn wait_or_kill(child: &mut Child, grace: Duration) -> bool {
    if wait_for_exit(child, grace) {
        return true;
    }
    let _ = child.kill();
    let _ = child.wait();
    false
}

/// The last `lines` lines of a log, for error messages.
pub fn log_tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let v: Vec<&str> = text.lines().collect();
    v[v.len().saturating_sub(lines)..].join("\n")
}

/// Polls `probe` until it answers (the learner's address once its gRPC answers), failing early
/// with the end of the log if the child exits first, and with SIGTERM sent to it if `limit`
/// passes.
pub fn wait_until_serving<T>(
    spec: &ProcessSpec,
    child: &mut Child,
    limit: Duration,
    mut probe: impl FnMut() -> Option<T>,
) -> Result<T, LaunchError> {
    let started = Instant::now();
    loop {
        let exited = child.try_wait().map_err(|source| LaunchError::Wait {
            name: spec.name.clone(),
            source,
        })?;
        if let Some(status) = exited {
            return Err(LaunchError::ExitedEarly {
                name: spec.name.clone(),
                status,
                log: spec.log.clone(),
                log_tail: log_tail(&spec.log, 20),
            });
        }
        if let Some(v) = probe() {
            return Ok(v);
        }
        if started.elapsed() > limit {
            terminate(child);
            return Err(LaunchError::NotServing {
                name: spec.name.clone(),
                limit_s: limit.as_secs(),
            });
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}
