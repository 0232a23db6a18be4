//! What a UDP driver reads: datagram headers, and the driver that answers them. Never
//! panics.
#![no_main]

use std::net::SocketAddr;
use std::time::Instant;

use auvnet_modem::udp::{Header, UdpConfig, UdpDriver};
use auvnet_modem::{Driver, Input};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = Header::decode(data);
    let peer = SocketAddr::from(([127, 0, 0, 1], 9));
    let mut driver = UdpDriver::new(UdpConfig::new(1), [(2, peer)].into_iter().collect());
    let now = Instant::now();
    driver.start(now);
    for datagram in data.split(|&b| b == 0xFF) {
        driver.handle_input(
            Input::Datagram {
                from: peer,
                bytes: datagram,
            },
            now,
        );
        while driver.poll_transmit().is_some() {}
        while driver.poll_event().is_some() {}
    }
});
