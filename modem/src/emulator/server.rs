//! The emulator on the network: modem `i` listens on TCP `PORT0 + i` (any free port when
//! `PORT0` is 0), one host connection at a time (a new one replaces the old, as after a
//! host's reconnect), and one task runs the `EmulatorCore` in real time scaled by the warp
//! factor. Its clock is tokio's, so a test that pauses tokio's time runs it as fast as the
//! events come.

use std::net::SocketAddr;

use auvnet_science::link::LinkConfig;
use auvnet_science::scenario::Scenario;
use auvnet_science::ConfigError;
use thiserror::Error;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinHandle;
use tokio::time::Instant;

use super::{
    EmulatorCore, EmulatorStats, Fault, Faults, LinkMedium, Medium, ModemSide, Positions,
    WorldConfig, ACK_BYTES,
};
use crate::driver::{Address, Protocol};
use crate::{evologics, whoi};

/// Emulator seconds on tokio's clock: `warp` emulator seconds pass per second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimClock {
    origin: Instant,
    warp: f64,
}

impl SimClock {
    /// Starts now. `warp` must be positive and finite.
    pub fn start(warp: f64) -> Result<Self, String> {
        if !(warp.is_finite() && warp > 0.0) {
            return Err(format!("warp must be a positive number, got {warp}"));
        }
        Ok(Self {
            origin: Instant::now(),
            warp,
        })
    }

    pub fn warp(&self) -> f64 {
        self.warp
    }

    pub fn now_s(&self) -> f64 {
        self.origin.elapsed().as_secs_f64() * self.warp
    }

    /// The instant at which `sim_s` emulator seconds will have passed.
    pub fn instant_at(&self, sim_s: f64) -> Instant {
        let real = (sim_s / self.warp).clamp(0.0, 1e9);
        let real = std::time::Duration::from_secs_f64(real);
        self.origin.checked_add(real).unwrap_or(self.origin)
    }
}

/// Which protocol the emulated modems speak.
#[derive(Debug, Clone, PartialEq)]
pub enum EmulatedProtocol {
    Evologics(evologics::ModemConfig),
    Whoi(whoi::ModemConfig),
}

impl EmulatedProtocol {
    /// The protocol's emulated modem with its defaults; `None` for UDP (no modem).
    pub fn default_for(protocol: Protocol) -> Option<Self> {
        match protocol {
            Protocol::Evologics => Some(EmulatedProtocol::Evologics(Default::default())),
            Protocol::Whoi => Some(EmulatedProtocol::Whoi(Default::default())),
            Protocol::Udp => None,
        }
    }

    pub fn protocol(&self) -> Protocol {
        match self {
            EmulatedProtocol::Evologics(_) => Protocol::Evologics,
            EmulatedProtocol::Whoi(_) => Protocol::Whoi,
        }
    }

    fn side(&self, address: Address) -> Box<dyn ModemSide> {
        match self {
            EmulatedProtocol::Evologics(c) => {
                Box::new(evologics::EmulatedModem::new(address, c.clone()))
            }
            EmulatedProtocol::Whoi(c) => Box::new(whoi::EmulatedModem::new(address, c.clone())),
        }
    }
}

/// Settings of an emulator.
#[derive(Debug, Clone, PartialEq)]
pub struct EmulatorConfig {
    pub protocol: EmulatedProtocol,
    /// One modem per AUV; modem `i` has address `i + 1`.
    pub modems: usize,
    /// Modem `i` listens on this host at this port + `i` (0: any free port for each).
    pub listen: SocketAddr,
    pub world: WorldConfig,
}

impl EmulatorConfig {
    pub fn new(protocol: EmulatedProtocol, modems: usize, listen: SocketAddr) -> Self {
        Self {
            protocol,
            modems,
            listen,
            world: WorldConfig::default(),
        }
    }
}

impl WorldConfig {
    /// An acknowledgement wait long enough for the round trip across `range_m` on `link`:
    /// from the end of a transmission, its propagation, the receiver finishing a frame of
    /// up to `max_frame_bytes` it may be sending, the acknowledgement's airtime and its
    /// propagation back, plus a second.
    pub fn for_range(range_m: f64, link: &LinkConfig, max_frame_bytes: u64) -> Self {
        let range_m = link
            .comms_range
            .map_or(range_m, |r| r.min(range_m))
            .max(0.0);
        let (speed, airtime) = link.acoustic.as_ref().map_or((1500.0, 0.0), |a| {
            (
                a.sound_speed_mps,
                a.transmit_time_s(max_frame_bytes.saturating_add(ACK_BYTES)),
            )
        });
        Self {
            ack_wait_s: 2.0 * range_m / speed + airtime + 1.0,
            ..Self::default()
        }
    }
}

/// Why an emulator did not start.
#[derive(Debug, Error)]
pub enum EmulatorError {
    #[error(transparent)]
    Link(#[from] ConfigError),
    #[error("{0}")]
    Clock(String),
    #[error("{protocol} has no modem to emulate")]
    NoModem { protocol: Protocol },
    #[error("emulator could not listen: {0}")]
    Io(#[from] std::io::Error),
}

enum Control {
    Accepted {
        modem: usize,
        stream: TcpStream,
    },
    Bytes {
        modem: usize,
        connection: u64,
        bytes: Vec<u8>,
    },
    Closed {
        modem: usize,
        connection: u64,
    },
    Inject {
        modem: usize,
        fault: Fault,
    },
    Disconnect {
        modem: usize,
    },
    Stats(oneshot::Sender<EmulatorStats>),
    Faults(usize, oneshot::Sender<Option<Faults>>),
}

/// Starts emulators.
pub struct Emulator;

impl Emulator {
    /// The emulator of a scenario's fleet (what `auvnet modem-sim` runs): modem `i` for AUV
    /// `i` on `listen`'s port + `i` with address `i + 1`, the scenario's link model seeded
    /// with `seed` (a perfect network where it has none), the AUVs at their start positions
    /// (update them through `EmulatorHandle::positions` as the fleet moves), and an
    /// acknowledgement wait for the area's diagonal.
    pub async fn start_for_scenario(
        scenario: &Scenario,
        protocol: Protocol,
        listen: SocketAddr,
        warp: f64,
        seed: u64,
    ) -> Result<EmulatorHandle, EmulatorError> {
        let emulated =
            EmulatedProtocol::default_for(protocol).ok_or(EmulatorError::NoModem { protocol })?;
        let fleet = scenario.auvs.len();
        let link = scenario.link.clone().unwrap_or_default();
        let area = &scenario.area;
        let diagonal = (area.x_max_m - area.x_min_m).hypot(area.y_max_m - area.y_min_m);
        let mut config = EmulatorConfig::new(emulated, fleet, listen);
        let max_frame = match protocol {
            Protocol::Whoi => whoi::RATES.iter().map(|&(b, f)| b * f).max().unwrap_or(0),
            _ => evologics::MAX_IM_PAYLOAD,
        };
        config.world = WorldConfig::for_range(diagonal, &link, max_frame as u64);
        let medium = LinkMedium::new(link, fleet, seed)?;
        let clock = SimClock::start(warp).map_err(EmulatorError::Clock)?;
        Ok(Self::start(
            config,
            Box::new(medium),
            Positions::from_scenario(scenario),
            clock,
        )
        .await?)
    }

    /// Binds every modem's listener, then runs until the handle is shut down or dropped.
    pub async fn start(
        config: EmulatorConfig,
        medium: Box<dyn Medium>,
        positions: Positions,
        clock: SimClock,
    ) -> std::io::Result<EmulatorHandle> {
        let mut listeners = Vec::with_capacity(config.modems);
        for i in 0..config.modems {
            let mut at = config.listen;
            if at.port() != 0 {
                let port = u16::try_from(i)
                    .ok()
                    .and_then(|i| at.port().checked_add(i))
                    .ok_or_else(|| {
                        std::io::Error::new(
                            std::io::ErrorKind::InvalidInput,
                            format!("port {} + {i} is beyond 65535", at.port()),
                        )
                    })?;
                at.set_port(port);
            }
            listeners.push(TcpListener::bind(at).await?);
        }
        let addrs = listeners
            .iter()
            .map(TcpListener::local_addr)
            .collect::<std::io::Result<Vec<_>>>()?;
        let addresses: Vec<Address> = (0..config.modems)
            .map(|i| u8::try_from(i + 1).unwrap_or(u8::MAX))
            .collect();
        let sides = addresses.iter().map(|&a| config.protocol.side(a)).collect();
        let core = EmulatorCore::new(sides, medium, positions.clone(), config.world.clone());
        let (control, rx) = mpsc::unbounded_channel();
        let mut tasks = Vec::new();
        for (modem, listener) in listeners.into_iter().enumerate() {
            let control = control.clone();
            tasks.push(tokio::spawn(async move {
                loop {
                    match listener.accept().await {
                        Ok((stream, _)) => {
                            let _ = stream.set_nodelay(true);
                            if control.send(Control::Accepted { modem, stream }).is_err() {
                                return;
                            }
                        }
                        Err(e) => tracing::warn!("emulated modem {modem}: accept failed: {e}"),
                    }
                }
            }));
        }
        let world = World {
            core,
            clock,
            control: control.clone(),
            connections: (0..config.modems).map(|_| None).collect(),
            next_connection: 0,
        };
        let task = tokio::spawn(world.run(rx));
        Ok(EmulatorHandle {
            addrs,
            addresses,
            control,
            positions,
            clock,
            task: Some(task),
            listeners: tasks,
        })
    }
}

/// A running emulator.
#[derive(Debug)]
pub struct EmulatorHandle {
    addrs: Vec<SocketAddr>,
    addresses: Vec<Address>,
    control: mpsc::UnboundedSender<Control>,
    positions: Positions,
    clock: SimClock,
    task: Option<JoinHandle<()>>,
    listeners: Vec<JoinHandle<()>>,
}

impl EmulatorHandle {
    /// Where modem `i` listens.
    pub fn local_addrs(&self) -> &[SocketAddr] {
        &self.addrs
    }

    /// Modem `i`'s acoustic address as it started (`i + 1`).
    pub fn addresses(&self) -> &[Address] {
        &self.addresses
    }

    /// The positions the medium reads; update them as the vehicles move.
    pub fn positions(&self) -> &Positions {
        &self.positions
    }

    pub fn clock(&self) -> SimClock {
        self.clock
    }

    pub fn inject(&self, modem: usize, fault: Fault) {
        let _ = self.control.send(Control::Inject { modem, fault });
    }

    /// Drops modem `modem`'s host connection, as a modem that resets its TCP server.
    pub fn disconnect(&self, modem: usize) {
        let _ = self.control.send(Control::Disconnect { modem });
    }

    pub async fn stats(&self) -> Option<EmulatorStats> {
        let (tx, rx) = oneshot::channel();
        self.control.send(Control::Stats(tx)).ok()?;
        rx.await.ok()
    }

    /// The faults still pending at modem `modem`.
    pub async fn faults(&self, modem: usize) -> Option<Faults> {
        let (tx, rx) = oneshot::channel();
        self.control.send(Control::Faults(modem, tx)).ok()?;
        rx.await.ok().flatten()
    }

    /// Closes every listener and connection and waits for the emulator to stop: its
    /// ports are free when this returns.
    pub async fn shutdown(mut self) {
        for listener in std::mem::take(&mut self.listeners) {
            listener.abort();
            let _ = listener.await;
        }
        if let Some(task) = self.task.take() {
            task.abort();
            let _ = task.await;
        }
    }
}

impl Drop for EmulatorHandle {
    fn drop(&mut self) {
        for listener in &self.listeners {
            listener.abort();
        }
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}

struct Connection {
    id: u64,
    writer: mpsc::UnboundedSender<Vec<u8>>,
    tasks: [JoinHandle<()>; 2],
}

impl Drop for Connection {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

struct World {
    core: EmulatorCore,
    clock: SimClock,
    control: mpsc::UnboundedSender<Control>,
    connections: Vec<Option<Connection>>,
    next_connection: u64,
}

impl World {
    async fn run(mut self, mut rx: mpsc::UnboundedReceiver<Control>) {
        loop {
            self.flush();
            let due = self.core.poll_timeout();
            // What is due now runs now: a timer would round it up to tokio's next tick.
            if let Some(at) = due.filter(|&at| at <= self.clock.now_s()) {
                self.core.handle_timeout(self.clock.now_s().max(at));
                // Control messages still get their turn between bursts of events.
                while let Ok(c) = rx.try_recv() {
                    self.control(c);
                }
                continue;
            }
            let sleep = async {
                match due {
                    Some(at) => tokio::time::sleep_until(self.clock.instant_at(at)).await,
                    None => std::future::pending().await,
                }
            };
            tokio::select! {
                control = rx.recv() => match control {
                    Some(c) => self.control(c),
                    None => return,
                },
                _ = sleep => {
                    // Never earlier than due, whatever the rounding of the clock.
                    let now = self.clock.now_s().max(due.unwrap_or(0.0));
                    self.core.handle_timeout(now);
                }
            }
        }
    }

    fn now(&self) -> f64 {
        self.clock.now_s()
    }

    fn flush(&mut self) {
        for modem in 0..self.connections.len() {
            let bytes = self.core.take_output(modem);
            if bytes.is_empty() {
                continue;
            }
            if let Some(c) = &self.connections[modem] {
                let _ = c.writer.send(bytes);
            }
        }
    }

    fn control(&mut self, control: Control) {
        match control {
            Control::Accepted { modem, stream } => self.accepted(modem, stream),
            Control::Bytes {
                modem,
                connection,
                bytes,
            } => {
                if self.is_current(modem, connection) {
                    let now = self.now();
                    // Events due before these bytes come first.
                    self.core.handle_timeout(now);
                    self.core.host_input(modem, &bytes, now);
                }
            }
            Control::Closed { modem, connection } => {
                if self.is_current(modem, connection) {
                    self.connections[modem] = None;
                    self.core.host_disconnected(modem);
                }
            }
            Control::Inject { modem, fault } => self.core.inject(modem, fault),
            Control::Disconnect { modem } => {
                if let Some(slot) = self.connections.get_mut(modem) {
                    *slot = None;
                    self.core.host_disconnected(modem);
                }
            }
            Control::Stats(reply) => {
                let _ = reply.send(self.core.stats().clone());
            }
            Control::Faults(modem, reply) => {
                let _ = reply.send(self.core.faults(modem));
            }
        }
    }

    fn is_current(&self, modem: usize, connection: u64) -> bool {
        self.connections
            .get(modem)
            .and_then(Option::as_ref)
            .is_some_and(|c| c.id == connection)
    }

    fn accepted(&mut self, modem: usize, stream: TcpStream) {
        if modem >= self.connections.len() {
            return;
        }
        self.next_connection += 1;
        let id = self.next_connection;
        let (mut reader, mut writer) = stream.into_split();
        let control = self.control.clone();
        let read = tokio::spawn(async move {
            let mut buf = vec![0u8; 16_384];
            loop {
                match reader.read(&mut buf).await {
                    Ok(0) | Err(_) => {
                        let _ = control.send(Control::Closed {
                            modem,
                            connection: id,
                        });
                        return;
                    }
                    Ok(n) => {
                        let bytes = buf[..n].to_vec();
                        let sent = control.send(Control::Bytes {
                            modem,
                            connection: id,
                            bytes,
                        });
                        if sent.is_err() {
                            return;
                        }
                    }
                }
            }
        });
        let (tx, mut outgoing) = mpsc::unbounded_channel::<Vec<u8>>();
        let write = tokio::spawn(async move {
            while let Some(bytes) = outgoing.recv().await {
                if writer.write_all(&bytes).await.is_err() {
                    return;
                }
            }
        });
        // A new host replaces the old one (whose connection this drops and closes).
        self.connections[modem] = Some(Connection {
            id,
            writer: tx,
            tasks: [read, write],
        });
        let now = self.now();
        self.core.host_connected(modem, now);
    }
}
