//! Control channels: the cooperative [`Control`] signal a running job polls between safe
//! points, and [`Controls`], the registry of the senders of the jobs running in this process.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use tokio::sync::watch;

/// Cooperative signal to a running job, checked between safe points (sweep steps).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Control {
    Run,
    Pause,
    Cancel,
    /// The server is stopping: checkpoint and return [`JobOutcome::Interrupted`](super::JobOutcome::Interrupted).
    Shutdown,
}

/// Receiving end of a job's control channel.
pub type ControlRx = watch::Receiver<Control>;

/// The control senders of the jobs claimed here, by job id (cheap to clone, shared).
#[derive(Clone, Default)]
pub(super) struct Controls(Arc<Mutex<HashMap<i64, watch::Sender<Control>>>>);

impl Controls {
    /// Opens the channel of a job just claimed (it starts at [`Control::Run`]).
    pub fn register(&self, id: i64) -> ControlRx {
        let (tx, rx) = watch::channel(Control::Run);
        self.0.lock().expect("controls lock").insert(id, tx);
        rx
    }

    /// Forgets the channel of a job that stopped.
    pub fn remove(&self, id: i64) {
        self.0.lock().expect("controls lock").remove(&id);
    }

    /// Sends `c` to job `id`; false if it is not running here.
    pub fn signal(&self, id: i64, c: Control) -> bool {
        match self.0.lock().expect("controls lock").get(&id) {
            Some(tx) => tx.send(c).is_ok(),
            None => false,
        }
    }

    /// Sends `c` to every job running here.
    pub fn signal_all(&self, c: Control) {
        for tx in self.0.lock().expect("controls lock").values() {
            let _ = tx.send(c);
        }
    }
}
