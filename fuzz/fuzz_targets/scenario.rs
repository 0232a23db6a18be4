//! What `run`, `launch` and every node read at start: any text as a scenario file, then
//! the checks against the wire's limits and the memory estimate. Never panics and never
//! allocates without bound (a scenario is refused with its field before anything is
//! built from it).
#![no_main]

use auvnet_nodes::limits::check_wire_limits;
use auvnet_science::scenario::Scenario;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(scenario) = Scenario::from_toml(text, &[]) {
        let _ = check_wire_limits(&scenario);
        let _ = scenario.check_memory();
    }
});
