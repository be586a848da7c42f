//! The threads that compute batches for the request loop (`--threads`).
//!
//! The loop hands a worker a [`Pending`] batch, whose run's engine it holds
//! alone, and gets the [`Computed`] batch back through a channel; an empty
//! message on an inproc socket wakes the loop's poll when one is ready.

use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use tracing::error;

use crate::service::{Computed, Pending};

/// Where the workers' wake-up messages go, inside the loop's ZeroMQ context.
const WAKE_ENDPOINT: &str = "inproc://litee-workers";

/// A batch handed out, numbered so the loop knows whose reply it is.
type Ticket = u64;

/// The worker threads and the loop's ends of their channels.
pub struct Workers {
    jobs: Option<mpsc::Sender<(Ticket, Box<Pending>)>>,
    done: mpsc::Receiver<(Ticket, Computed)>,
    wake: zmq::Socket,
    threads: Vec<JoinHandle<()>>,
}

impl Workers {
    /// Starts `count` workers in `context`.
    pub fn start(context: &zmq::Context, count: usize) -> Result<Self, String> {
        let wake = context
            .socket(zmq::PULL)
            .and_then(|socket| socket.bind(WAKE_ENDPOINT).map(|()| socket))
            .map_err(|e| format!("cannot make the workers' wake-up socket: {e}"))?;
        let (jobs, inbox) = mpsc::channel::<(Ticket, Box<Pending>)>();
        let inbox = Arc::new(Mutex::new(inbox));
        let (finished, done) = mpsc::channel();
        let mut threads = Vec::with_capacity(count);
        for index in 0..count {
            let push = context
                .socket(zmq::PUSH)
                .and_then(|socket| socket.connect(WAKE_ENDPOINT).map(|()| socket))
                .map_err(|e| format!("cannot connect a worker's wake-up socket: {e}"))?;
            let (inbox, finished) = (Arc::clone(&inbox), finished.clone());
            let thread = std::thread::Builder::new()
                .name(format!("litee-worker-{index}"))
                .spawn(move || work(&inbox, &finished, &push))
                .map_err(|e| format!("cannot start worker thread {index}: {e}"))?;
            threads.push(thread);
        }
        Ok(Workers {
            jobs: Some(jobs),
            done,
            wake,
            threads,
        })
    }

    /// Hands `pending` to the next free worker.
    pub fn send(&self, ticket: Ticket, pending: Box<Pending>) {
        if let Some(jobs) = &self.jobs {
            // The workers outlive the sender, so this cannot fail.
            let _ = jobs.send((ticket, pending));
        }
    }

    /// The socket that is readable when a batch is computed.
    pub fn wake(&self) -> &zmq::Socket {
        &self.wake
    }

    /// The batches computed since the last call, with their tickets.
    pub fn take_done(&self) -> Vec<(Ticket, Computed)> {
        while self.wake.recv_bytes(zmq::DONTWAIT).is_ok() {}
        self.done.try_iter().collect()
    }

    /// Waits for the next computed batch.
    pub fn wait(&self) -> Option<(Ticket, Computed)> {
        self.done.recv().ok()
    }
}

impl Drop for Workers {
    fn drop(&mut self) {
        self.jobs = None; // each worker's recv then fails, and it stops
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}

/// A worker's life: compute each batch it is handed, send it back, wake the loop.
fn work(
    inbox: &Mutex<mpsc::Receiver<(Ticket, Box<Pending>)>>,
    finished: &mpsc::Sender<(Ticket, Computed)>,
    wake: &zmq::Socket,
) {
    loop {
        // The lock is held only while waiting for a batch, not computing it.
        let next = match inbox.lock() {
            Ok(inbox) => inbox.recv(),
            Err(_) => return,
        };
        let Ok((ticket, pending)) = next else { return };
        if finished.send((ticket, pending.compute())).is_err() {
            return;
        }
        if let Err(e) = wake.send(&[][..], 0) {
            error!(error = %e, "worker could not wake the request loop");
        }
    }
}
