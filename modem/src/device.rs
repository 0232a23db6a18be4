//! Where a modem is: `tcp:HOST:PORT`, `serial:PATH[:BAUD]` or, for the UDP driver,
//! `udp:BIND[,ADDR=HOST:PORT]...` (the local socket, then one `address=socket` per peer).
//! Parsing names the part at fault; `open` gives the transport the runner reads and writes.

use std::collections::BTreeMap;
use std::fmt;
use std::net::SocketAddr;
use std::str::FromStr;

use thiserror::Error;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::{TcpStream, UdpSocket};

use crate::driver::{Address, Protocol};

/// The baud rate of a serial device given without one (the Micro-Modem's default).
pub const DEFAULT_BAUD: u32 = 19_200;

/// A UDP socket and the peers it sends to, by acoustic address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UdpDevice {
    pub bind: SocketAddr,
    pub peers: BTreeMap<Address, SocketAddr>,
}

impl UdpDevice {
    /// A fleet on one host: AUV `i` (address `i + 1`) on `host:base_port + i`, each AUV's
    /// peers all the others.
    pub fn fleet(
        host: [u8; 4],
        base_port: u16,
        fleet: usize,
        auv: usize,
    ) -> Result<Self, DeviceError> {
        let socket = |i: usize| -> Result<SocketAddr, DeviceError> {
            let port = u16::try_from(i)
                .ok()
                .and_then(|i| base_port.checked_add(i))
                .ok_or(DeviceError::BadPort {
                    text: format!("{base_port} + {i}"),
                })?;
            Ok(SocketAddr::from((host, port)))
        };
        let address = |i: usize| -> Result<Address, DeviceError> {
            u8::try_from(i + 1)
                .ok()
                .filter(|&a| a < crate::udp::BROADCAST)
                .ok_or(DeviceError::BadPeer {
                    text: format!("AUV {i}"),
                    reason: "a fleet of at most 254".into(),
                })
        };
        let peers = (0..fleet)
            .filter(|&i| i != auv)
            .map(|i| Ok((address(i)?, socket(i)?)))
            .collect::<Result<_, DeviceError>>()?;
        Ok(Self {
            bind: socket(auv)?,
            peers,
        })
    }
}

/// A modem's transport.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Device {
    Tcp { host: String, port: u16 },
    Serial { path: String, baud: u32 },
    Udp(UdpDevice),
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum DeviceError {
    #[error("device {spec:?}: expected tcp:HOST:PORT, serial:PATH[:BAUD] or udp:BIND[,ADDR=HOST:PORT]...")]
    Scheme { spec: String },
    #[error("device {spec:?}: {what} is missing")]
    Missing { spec: String, what: &'static str },
    #[error("device {spec:?}: host {host:?}: {reason}")]
    BadHost {
        spec: String,
        host: String,
        reason: &'static str,
    },
    #[error("port {text:?} is not a number in 1..=65535")]
    BadPort { text: String },
    #[error("baud rate {text:?} is not a positive number")]
    BadBaud { text: String },
    #[error("{text:?} is not a socket address (HOST:PORT, [IPv6]:PORT): {reason}")]
    BadSocket { text: String, reason: String },
    #[error("peer {text:?}: {reason}")]
    BadPeer { text: String, reason: String },
    #[error("protocol {protocol} cannot use device {device}")]
    Mismatch { protocol: Protocol, device: String },
}

fn socket(text: &str) -> Result<SocketAddr, DeviceError> {
    text.parse()
        .map_err(|e: std::net::AddrParseError| DeviceError::BadSocket {
            text: text.to_string(),
            reason: e.to_string(),
        })
}

fn port(text: &str) -> Result<u16, DeviceError> {
    text.parse::<u16>()
        .ok()
        .filter(|&p| p > 0)
        .ok_or_else(|| DeviceError::BadPort {
            text: text.to_string(),
        })
}

impl FromStr for Device {
    type Err = DeviceError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let missing = |what| DeviceError::Missing {
            spec: spec.to_string(),
            what,
        };
        let (scheme, rest) = spec.split_once(':').ok_or_else(|| DeviceError::Scheme {
            spec: spec.to_string(),
        })?;
        match scheme {
            "tcp" => {
                let (host, p) = rest.rsplit_once(':').ok_or_else(|| missing("the port"))?;
                // An IPv6 host must be in brackets, both of them, so that its colons are
                // not read as the port's: `tcp:[::1:80` is refused, not taken as [::1]:80.
                let host = match host.strip_prefix('[') {
                    Some(inner) => inner
                        .strip_suffix(']')
                        .ok_or_else(|| DeviceError::BadHost {
                            spec: spec.to_string(),
                            host: host.to_string(),
                            reason: "an IPv6 address opened with '[' is not closed with ']'",
                        })?,
                    None if host.contains([':', '[', ']']) => {
                        return Err(DeviceError::BadHost {
                            spec: spec.to_string(),
                            host: host.to_string(),
                            reason: "an IPv6 address goes in brackets, tcp:[ADDRESS]:PORT",
                        })
                    }
                    None => host,
                };
                if host.is_empty() {
                    return Err(missing("the host"));
                }
                if host.contains(['[', ']']) {
                    return Err(DeviceError::BadHost {
                        spec: spec.to_string(),
                        host: host.to_string(),
                        reason: "brackets inside the address",
                    });
                }
                Ok(Device::Tcp {
                    host: host.to_string(),
                    port: port(p)?,
                })
            }
            "serial" => {
                if rest.is_empty() {
                    return Err(missing("the path"));
                }
                let (path, baud) = match rest.rsplit_once(':') {
                    Some((path, b)) if !path.is_empty() => {
                        let baud = b.parse::<u32>().ok().filter(|&b| b > 0).ok_or_else(|| {
                            DeviceError::BadBaud {
                                text: b.to_string(),
                            }
                        })?;
                        (path, baud)
                    }
                    _ => (rest, DEFAULT_BAUD),
                };
                Ok(Device::Serial {
                    path: path.to_string(),
                    baud,
                })
            }
            "udp" => {
                let mut parts = rest.split(',');
                let bind = parts
                    .next()
                    .filter(|b| !b.is_empty())
                    .ok_or_else(|| missing("the socket to bind"))?;
                let bind = socket(bind)?;
                let mut peers = BTreeMap::new();
                for part in parts {
                    let (address, sock) =
                        part.split_once('=').ok_or_else(|| DeviceError::BadPeer {
                            text: part.to_string(),
                            reason: "expected ADDRESS=HOST:PORT".into(),
                        })?;
                    let address = address
                        .parse::<Address>()
                        .ok()
                        .filter(|&a| a < crate::udp::BROADCAST)
                        .ok_or_else(|| DeviceError::BadPeer {
                            text: part.to_string(),
                            reason: format!("address {address:?} is not in 0..=254"),
                        })?;
                    if peers.insert(address, socket(sock)?).is_some() {
                        return Err(DeviceError::BadPeer {
                            text: part.to_string(),
                            reason: format!("address {address} is given twice"),
                        });
                    }
                }
                Ok(Device::Udp(UdpDevice { bind, peers }))
            }
            _ => Err(DeviceError::Scheme {
                spec: spec.to_string(),
            }),
        }
    }
}

impl fmt::Display for Device {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Device::Tcp { host, port } if host.contains(':') => write!(f, "tcp:[{host}]:{port}"),
            Device::Tcp { host, port } => write!(f, "tcp:{host}:{port}"),
            Device::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
            Device::Udp(u) => {
                write!(f, "udp:{}", u.bind)?;
                for (a, s) in &u.peers {
                    write!(f, ",{a}={s}")?;
                }
                Ok(())
            }
        }
    }
}

/// A byte stream to a modem.
pub trait ByteStream: AsyncRead + AsyncWrite + Unpin + Send {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send> ByteStream for T {}

/// An open transport.
pub enum Link {
    Stream(Box<dyn ByteStream>),
    Datagram(UdpSocket),
}

impl fmt::Debug for Link {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Link::Stream(_) => f.write_str("Link::Stream"),
            Link::Datagram(s) => write!(f, "Link::Datagram({:?})", s.local_addr().ok()),
        }
    }
}

impl Device {
    /// Connects (TCP), opens (serial, 8N1, no flow control) or binds (UDP).
    pub async fn open(&self) -> std::io::Result<Link> {
        match self {
            Device::Tcp { host, port } => {
                let stream = TcpStream::connect((host.as_str(), *port)).await?;
                // Commands are short and latency matters more than packets.
                stream.set_nodelay(true)?;
                Ok(Link::Stream(Box::new(stream)))
            }
            Device::Serial { path, baud } => {
                use tokio_serial::SerialPortBuilderExt;
                let port = tokio_serial::new(path, *baud)
                    .data_bits(tokio_serial::DataBits::Eight)
                    .parity(tokio_serial::Parity::None)
                    .stop_bits(tokio_serial::StopBits::One)
                    .flow_control(tokio_serial::FlowControl::None)
                    .open_native_async()
                    .map_err(std::io::Error::from)?;
                Ok(Link::Stream(Box::new(port)))
            }
            Device::Udp(u) => Ok(Link::Datagram(UdpSocket::bind(u.bind).await?)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_print_back() {
        for spec in [
            "tcp:127.0.0.1:9200",
            "tcp:modem.local:9201",
            "tcp:[::1]:9200",
            "serial:/dev/ttyUSB0:19200",
            "serial:/dev/ttyS1:115200",
            "udp:127.0.0.1:5001,2=127.0.0.1:5002,3=10.0.0.3:5000",
            "udp:0.0.0.0:5001",
        ] {
            let device: Device = spec.parse().unwrap();
            assert_eq!(device.to_string(), spec);
        }
        assert_eq!(
            "serial:/dev/ttyUSB0".parse::<Device>().unwrap(),
            Device::Serial {
                path: "/dev/ttyUSB0".into(),
                baud: DEFAULT_BAUD
            }
        );
    }

    #[test]
    fn errors_name_the_part_at_fault() {
        let err = |spec: &str| spec.parse::<Device>().unwrap_err().to_string();
        assert!(
            err("tcp:localhost").contains("port is missing"),
            "{}",
            err("tcp:localhost")
        );
        assert!(err("tcp::9200").contains("host is missing"));
        // An IPv6 host half in brackets, or not in them, is refused naming it.
        let half = err("tcp:[::1:80");
        assert!(
            half.contains("host \"[::1\"") && half.contains("not closed"),
            "{half}"
        );
        assert!(
            err("tcp:::1:80").contains("in brackets"),
            "{}",
            err("tcp:::1:80")
        );
        assert!(err("tcp:::1]:80").contains("host \"::1]\""));
        assert!(err("tcp:[[::1]]:80").contains("brackets inside"));
        assert!(err("tcp:[]:80").contains("host is missing"));
        assert!(err("tcp:h:99999").contains("\"99999\""));
        assert!(err("tcp:h:0").contains("\"0\""));
        assert!(err("serial:").contains("path is missing"));
        assert!(err("serial:/dev/x:fast").contains("baud rate \"fast\""));
        assert!(err("udp:").contains("socket to bind"));
        assert!(err("udp:1.2.3.4").contains("\"1.2.3.4\" is not a socket address"));
        assert!(err("udp:127.0.0.1:1,2").contains("ADDRESS=HOST:PORT"));
        assert!(err("udp:127.0.0.1:1,300=127.0.0.1:2").contains("\"300\""));
        assert!(err("udp:127.0.0.1:1,2=127.0.0.1:2,2=127.0.0.1:3").contains("twice"));
        assert!(err("usb:/dev/x").contains("expected tcp:HOST:PORT"));
        assert!(err("9200").contains("expected"));
    }

    #[test]
    fn a_fleet_on_one_host() {
        let d = UdpDevice::fleet([127, 0, 0, 1], 6000, 3, 1).unwrap();
        assert_eq!(d.bind, "127.0.0.1:6001".parse().unwrap());
        let peers: Vec<_> = d.peers.iter().map(|(&a, s)| (a, s.port())).collect();
        assert_eq!(peers, [(1, 6000), (3, 6002)]);
        assert!(UdpDevice::fleet([127, 0, 0, 1], 65_535, 2, 0).is_err());
    }
}
