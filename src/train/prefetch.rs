//! Background batch preparation: a worker thread owns the batch source and prepares micro-batch
//! `i + 1, i + 2, …` (decode, resize, VAE encode, targets) while the model trains on `i`, so the
//! model waits on data only when preparing a batch takes longer than a step. Batches are a pure
//! function of their index, so a jump (resume, a restart) just re-aims the worker and discards
//! what it had prepared; the numbers are exactly those of the synchronous source.

use std::sync::mpsc::{channel, sync_channel, Receiver, Sender};
use std::thread::JoinHandle;

use candle_core::Tensor;

use super::trainer::BatchSource;
use super::TrainError;
use crate::wam::WorldActionModel;

type Item<B> = (u64, Result<(B, Option<Tensor>), TrainError>);

/// A [`BatchSource`] that prepares up to `depth` micro-batches ahead on a worker thread.
pub struct Prefetch<B> {
    cmd: Sender<u64>,
    rx: Receiver<Item<B>>,
    next: Option<u64>,
    worker: Option<JoinHandle<()>>,
}

impl<B: Send + 'static> Prefetch<B> {
    /// Move `get` (micro-batch `index` → batch, targets) onto a worker thread that keeps up to
    /// `depth` batches ready (at least 1).
    pub fn spawn<F>(mut get: F, depth: usize) -> Self
    where
        F: FnMut(u64) -> Result<(B, Option<Tensor>), TrainError> + Send + 'static,
    {
        let (cmd, cmd_rx) = channel::<u64>();
        let (tx, rx) = sync_channel::<Item<B>>(depth.max(1) - 1);
        let worker = std::thread::Builder::new()
            .name("robust-wam-data".into())
            .spawn(move || {
                let Ok(mut cur) = cmd_rx.recv() else { return };
                loop {
                    while let Ok(i) = cmd_rx.try_recv() {
                        cur = i;
                    }
                    let item = get(cur);
                    if tx.send((cur, item)).is_err() {
                        return;
                    }
                    cur += 1;
                }
            })
            .expect("spawn the data thread");
        Self {
            cmd,
            rx,
            next: None,
            worker: Some(worker),
        }
    }

    /// Micro-batch `index` (waits for the worker when it is not ready yet).
    pub fn fetch(&mut self, index: u64) -> Result<(B, Option<Tensor>), TrainError> {
        if self.next != Some(index) {
            self.cmd
                .send(index)
                .map_err(|_| TrainError::Data("the data thread stopped".into()))?;
        }
        loop {
            let (j, item) = self
                .rx
                .recv()
                .map_err(|_| TrainError::Data("the data thread stopped (panicked?)".into()))?;
            if j == index {
                self.next = Some(index + 1);
                return item;
            }
        }
    }
}

impl<B> Drop for Prefetch<B> {
    fn drop(&mut self) {
        // closing the receiver ends the worker at its next send
        let (_, dead) = sync_channel(0);
        drop(std::mem::replace(&mut self.rx, dead));
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

impl<M: WorldActionModel> BatchSource<M> for Prefetch<M::Batch>
where
    M::Batch: Send + 'static,
{
    fn get(&mut self, index: u64) -> Result<(M::Batch, Option<Tensor>), TrainError> {
        self.fetch(index)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_items_in_order_and_after_jumps() {
        let mut p = Prefetch::spawn(|i| Ok((i * 10, None)), 3);
        for i in 0..5 {
            assert_eq!(p.fetch(i).unwrap().0, i * 10);
        }
        assert_eq!(p.fetch(42).unwrap().0, 420); // jump ahead
        assert_eq!(p.fetch(43).unwrap().0, 430);
        assert_eq!(p.fetch(1).unwrap().0, 10); // jump back
    }

    #[test]
    fn errors_come_through() {
        let mut p: Prefetch<u64> = Prefetch::spawn(
            |i| {
                if i == 2 {
                    Err(TrainError::Data("bad frame".into()))
                } else {
                    Ok((i, None))
                }
            },
            2,
        );
        assert!(p.fetch(0).is_ok());
        assert!(p.fetch(1).is_ok());
        assert!(p.fetch(2).unwrap_err().to_string().contains("bad frame"));
        assert_eq!(p.fetch(3).unwrap().0, 3);
    }
}
