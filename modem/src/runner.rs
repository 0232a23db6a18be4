//! The async shell around a driver: a task that opens the device, feeds the driver every
//! byte read and the time, writes what it asks, and, when the modem goes away (or will
//! not start), reconnects with exponential backoff. Its handle (`Modem`) never blocks: a
//! send is checked and queued at once, refused at once when the queue is full, and ended
//! `NotConnected` while there is no modem; every send ends in one `Finished` event.
//!
//! ```no_run
//! # async fn demo() -> Result<(), Box<dyn std::error::Error>> {
//! use auvnet_modem::{Destination, DriverConfig, DriverEvent, Modem, OutgoingFrame, Protocol, Reconnect};
//! let config = DriverConfig::new(Protocol::Evologics, 1);
//! let mut modem = Modem::spawn(config, "tcp:127.0.0.1:9200".parse()?, Reconnect::default())?;
//! let id = modem.send(OutgoingFrame { destination: Destination::Unicast(2), payload: b"hi".to_vec(), ack: true })?;
//! while let Some(event) = modem.next_event().await {
//!     if let DriverEvent::Finished { id: done, fate } = event {
//!         if done == id { println!("{fate:?}"); break; }
//!     }
//! }
//! # Ok(()) }
//! ```

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;
use tokio::io::{AsyncReadExt, AsyncWriteExt, ReadHalf, WriteHalf};
use tokio::net::UdpSocket;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio::time::Instant;

use crate::device::{ByteStream, Device, DeviceError, Link};
use crate::driver::{
    AnyDriver, Counters, Driver, DriverConfig, DriverEvent, FrameRules, Input, ModemInfo,
    ModemState, OutgoingFrame, SendError, SendFate, SendId, Transmit,
};

/// How the runner reconnects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reconnect {
    /// The first wait after a failure; doubled after each failure in a row.
    pub initial: Duration,
    pub max: Duration,
    /// How long one connection attempt may take.
    pub connect_timeout: Duration,
    /// How long one write may take before the link counts as lost.
    pub write_timeout: Duration,
}

impl Default for Reconnect {
    fn default() -> Self {
        Self {
            initial: Duration::from_millis(100),
            max: Duration::from_secs(5),
            connect_timeout: Duration::from_secs(5),
            write_timeout: Duration::from_secs(5),
        }
    }
}

/// A snapshot of the modem as the runner sees it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ModemStatus {
    pub connected: bool,
    pub state: ModemState,
    pub info: ModemInfo,
    pub counters: Counters,
}

/// Sends queued to the runner at most (beyond them `send` answers `QueueFull`).
const COMMAND_QUEUE: usize = 256;
/// Events held for a caller that does not read them; the runner waits beyond.
const EVENT_QUEUE: usize = 1024;

#[derive(Debug)]
struct SendCommand {
    id: SendId,
    frame: OutgoingFrame,
}

/// A cloneable, never-blocking way to send through a `Modem`.
#[derive(Debug, Clone)]
pub struct ModemSender {
    commands: mpsc::Sender<SendCommand>,
    rules: FrameRules,
    next_id: Arc<AtomicU64>,
}

impl ModemSender {
    /// Queues a frame; its fate comes as `DriverEvent::Finished` with the returned id.
    /// Refused at once, nothing written, if it breaks the protocol's rules (a payload over
    /// the frame limit, ...), the queue is full, or the runner is gone.
    pub fn send(&self, frame: OutgoingFrame) -> Result<SendId, SendError> {
        self.rules.check(&frame)?;
        let id = SendId(self.next_id.fetch_add(1, Ordering::Relaxed));
        self.commands
            .try_send(SendCommand { id, frame })
            .map_err(|e| match e {
                mpsc::error::TrySendError::Full(_) => SendError::QueueFull(COMMAND_QUEUE),
                mpsc::error::TrySendError::Closed(_) => SendError::Closed,
            })?;
        Ok(id)
    }

    pub fn rules(&self) -> &FrameRules {
        &self.rules
    }

    pub fn max_payload(&self) -> usize {
        self.rules.max_payload
    }
}

/// A driver running on its device, reconnecting as needed.
#[derive(Debug)]
pub struct Modem {
    sender: ModemSender,
    events: mpsc::Receiver<DriverEvent>,
    status: watch::Receiver<ModemStatus>,
    stop: watch::Sender<bool>,
    task: Option<JoinHandle<()>>,
}

impl Modem {
    /// Starts the runner task on the current tokio runtime. Fails at once only if the
    /// configuration cannot use the device (a UDP driver on `tcp:`, ...).
    pub fn spawn(
        config: DriverConfig,
        device: Device,
        reconnect: Reconnect,
    ) -> Result<Self, DeviceError> {
        let driver = config.build(&device)?;
        Ok(Self::spawn_driver(driver, device, reconnect))
    }

    /// As `spawn`, with a driver built by the caller.
    pub fn spawn_driver(driver: AnyDriver, device: Device, reconnect: Reconnect) -> Self {
        let (commands_tx, commands) = mpsc::channel(COMMAND_QUEUE);
        let (events_tx, events) = mpsc::channel(EVENT_QUEUE);
        let initial = ModemStatus {
            connected: false,
            state: ModemState::Disconnected,
            info: driver.info().clone(),
            counters: driver.counters().clone(),
        };
        let (status_tx, status) = watch::channel(initial);
        let (stop, stop_rx) = watch::channel(false);
        let sender = ModemSender {
            commands: commands_tx,
            rules: driver.rules(),
            next_id: Arc::new(AtomicU64::new(1)),
        };
        let runner = Runner {
            driver,
            device,
            reconnect,
            commands,
            events: events_tx,
            status: status_tx,
            stop: stop_rx,
            connected: false,
            extra: Counters::default(),
        };
        let task = tokio::spawn(runner.run());
        Self {
            sender,
            events,
            status,
            stop,
            task: Some(task),
        }
    }

    pub fn send(&self, frame: OutgoingFrame) -> Result<SendId, SendError> {
        self.sender.send(frame)
    }

    pub fn sender(&self) -> ModemSender {
        self.sender.clone()
    }

    pub fn max_payload(&self) -> usize {
        self.sender.max_payload()
    }

    /// The next event; `None` once the runner has stopped.
    pub async fn next_event(&mut self) -> Option<DriverEvent> {
        self.events.recv().await
    }

    pub fn try_next_event(&mut self) -> Option<DriverEvent> {
        self.events.try_recv().ok()
    }

    pub fn status(&self) -> ModemStatus {
        self.status.borrow().clone()
    }

    /// Changes whenever the status does (for a caller that waits on it).
    pub fn status_watch(&self) -> watch::Receiver<ModemStatus> {
        self.status.clone()
    }

    /// Stops the runner (closing the link) and waits for it.
    pub async fn shutdown(mut self) {
        let _ = self.stop.send(true);
        if let Some(task) = self.task.take() {
            let _ = task.await;
        }
    }
}

impl Drop for Modem {
    fn drop(&mut self) {
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}

enum Transport {
    Stream {
        reader: ReadHalf<Box<dyn ByteStream>>,
        writer: WriteHalf<Box<dyn ByteStream>>,
    },
    Datagram(UdpSocket),
}

struct Runner {
    driver: AnyDriver,
    device: Device,
    reconnect: Reconnect,
    commands: mpsc::Receiver<SendCommand>,
    events: mpsc::Sender<DriverEvent>,
    status: watch::Sender<ModemStatus>,
    stop: watch::Receiver<bool>,
    connected: bool,
    /// What the runner counts itself (sends with no modem, connections).
    extra: Counters,
}

enum Ended {
    Stopped,
    Lost(String),
}

impl Runner {
    fn publish(&self) {
        let mut counters = self.driver.counters().clone();
        counters.not_connected += self.extra.not_connected;
        counters.connects = self.extra.connects;
        let status = ModemStatus {
            connected: self.connected,
            state: if self.connected {
                self.driver.state().clone()
            } else {
                ModemState::Disconnected
            },
            info: self.driver.info().clone(),
            counters,
        };
        self.status.send_if_modified(|s| {
            if *s == status {
                false
            } else {
                *s = status;
                true
            }
        });
    }

    async fn emit(&self, event: DriverEvent) {
        // A caller that dropped its receiver gets nothing; the runner goes on.
        let _ = self.events.send(event).await;
    }

    async fn refuse(&mut self, command: SendCommand) {
        self.extra.not_connected += 1;
        self.emit(DriverEvent::Finished {
            id: command.id,
            fate: SendFate::NotConnected,
        })
        .await;
        self.publish();
    }

    /// Waits `delay` (or less, if stopped), ending every send that comes meanwhile.
    async fn wait(&mut self, delay: Duration) -> bool {
        let now = Instant::now();
        let until = now.checked_add(delay).unwrap_or(now);
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(until) => return true,
                _ = self.stop.changed() => return false,
                command = self.commands.recv() => match command {
                    Some(c) => self.refuse(c).await,
                    None => return false,
                },
            }
        }
    }

    async fn open(&mut self) -> Option<std::io::Result<Link>> {
        let device = self.device.clone();
        let attempt = tokio::time::timeout(self.reconnect.connect_timeout, async move {
            device.open().await
        });
        tokio::pin!(attempt);
        loop {
            tokio::select! {
                result = &mut attempt => {
                    return Some(result.unwrap_or_else(|_| {
                        Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "connection timed out"))
                    }))
                }
                _ = self.stop.changed() => return None,
                command = self.commands.recv() => match command {
                    Some(c) => self.refuse(c).await,
                    None => return None,
                },
            }
        }
    }

    async fn run(mut self) {
        let mut backoff = self.reconnect.initial;
        let mut announced_down = false;
        loop {
            let link = match self.open().await {
                None => return,
                Some(Ok(link)) => link,
                Some(Err(e)) => {
                    if !announced_down {
                        announced_down = true;
                        let reason = format!("{}: {e}", self.device);
                        tracing::warn!("modem {reason}; retrying");
                        self.emit(DriverEvent::Disconnected { reason }).await;
                    }
                    if !self.wait(backoff).await {
                        return;
                    }
                    backoff = backoff.saturating_mul(2).min(self.reconnect.max);
                    continue;
                }
            };
            self.connected = true;
            self.extra.connects += 1;
            self.emit(DriverEvent::Connected).await;
            let transport = match link {
                Link::Stream(stream) => {
                    let (reader, writer) = tokio::io::split(stream);
                    Transport::Stream { reader, writer }
                }
                Link::Datagram(socket) => Transport::Datagram(socket),
            };
            self.driver.start(Instant::now().into_std());
            let ended = self.session(transport, &mut backoff).await;
            self.connected = false;
            self.driver.link_lost(Instant::now().into_std());
            self.flush_events().await;
            self.publish();
            match ended {
                Ended::Stopped => return,
                Ended::Lost(reason) => {
                    tracing::warn!("modem {}: {reason}; reconnecting", self.device);
                    self.emit(DriverEvent::Disconnected { reason }).await;
                    // This outage is announced; the next one will be, after a connection.
                    announced_down = true;
                    if !self.wait(backoff).await {
                        return;
                    }
                    backoff = backoff.saturating_mul(2).min(self.reconnect.max);
                }
            }
        }
    }

    async fn flush_events(&mut self) {
        while let Some(event) = self.driver.poll_event() {
            self.emit(event).await;
        }
    }

    /// Writes what the driver asks and passes on its events.
    async fn flush(&mut self, transport: &mut Transport) -> Result<(), String> {
        while let Some(transmit) = self.driver.poll_transmit() {
            match (transmit, &mut *transport) {
                (Transmit::Stream(bytes), Transport::Stream { writer, .. }) => {
                    let write = async {
                        writer.write_all(&bytes).await?;
                        writer.flush().await
                    };
                    match tokio::time::timeout(self.reconnect.write_timeout, write).await {
                        Ok(Ok(())) => {}
                        Ok(Err(e)) => return Err(format!("write failed: {e}")),
                        Err(_) => return Err("write timed out".to_string()),
                    }
                }
                (Transmit::Datagram { to, bytes }, Transport::Datagram(socket)) => {
                    if let Err(e) = socket.send_to(&bytes, to).await {
                        tracing::debug!("udp: send to {to} failed: {e}");
                    }
                }
                _ => tracing::error!("driver and transport disagree on the kind of link"),
            }
        }
        self.flush_events().await;
        self.publish();
        Ok(())
    }

    async fn session(&mut self, mut transport: Transport, backoff: &mut Duration) -> Ended {
        let mut buf = vec![0u8; 65_536];
        let datagrams = matches!(transport, Transport::Datagram(_));
        loop {
            if let Err(reason) = self.flush(&mut transport).await {
                return Ended::Lost(reason);
            }
            match self.driver.state() {
                ModemState::Unresponsive { reason } => {
                    return Ended::Lost(format!("modem unresponsive: {reason}"))
                }
                // Only a modem that started resets the backoff: one that accepts the
                // connection and never answers is retried ever more slowly.
                ModemState::Ready => *backoff = self.reconnect.initial,
                _ => {}
            }
            let deadline = self.driver.poll_timeout().map(Instant::from_std);
            let read = async {
                match &mut transport {
                    Transport::Stream { reader, .. } => reader
                        .read(&mut buf)
                        .await
                        .map(|n| (buf[..n].to_vec(), None)),
                    Transport::Datagram(socket) => socket
                        .recv_from(&mut buf)
                        .await
                        .map(|(n, from)| (buf[..n].to_vec(), Some(from))),
                }
            };
            tokio::select! {
                _ = self.stop.changed() => return Ended::Stopped,
                read = read => {
                    let now = Instant::now().into_std();
                    match read {
                        Ok((bytes, None)) if bytes.is_empty() => {
                            return Ended::Lost("the modem closed the connection".into())
                        }
                        Ok((bytes, None)) => self.driver.handle_input(Input::Stream(&bytes), now),
                        Ok((bytes, Some(from))) => self.driver.handle_input(
                            Input::Datagram { from, bytes: &bytes },
                            now,
                        ),
                        // A UDP socket reports an unreachable peer as an error; it is
                        // still there.
                        Err(e) if datagrams => {
                            tracing::debug!("udp: receive failed: {e}");
                        }
                        Err(e) => return Ended::Lost(format!("read failed: {e}")),
                    }
                }
                command = self.commands.recv() => match command {
                    None => return Ended::Stopped,
                    Some(SendCommand { id, frame }) => {
                        let now = Instant::now().into_std();
                        if let Err(e) = self.driver.send(id, frame, now) {
                            self.emit(DriverEvent::Finished { id, fate: SendFate::Refused(e) }).await;
                        }
                    }
                },
                _ = async {
                    match deadline {
                        Some(d) => tokio::time::sleep_until(d).await,
                        None => std::future::pending().await,
                    }
                } => {
                    self.driver.handle_timeout(Instant::now().into_std());
                }
            }
        }
    }
}
