//! The Foxglove layout of a run (`DIR/foxglove-layout.json`): the repository's
//! `launch/foxglove-layout.json` (a 3D panel on the area, a Plot of the presence per
//! replica and the declaration, a Plot of the link counters, the log) made to fit the run's
//! fleet and area: a track, plan and particle layer in the 3D panel and a presence line
//! per AUV of the run, none for AUVs it does not have, and the camera and grid on its area.
//! The repository's file is this layout of the default scenario (a test checks it), so that
//! it opens the default run as it is.

use auvnet_science::scenario::Scenario;
use serde_json::{json, Value};

use crate::{ReportError, Result};

/// The repository's layout, the template.
const TEMPLATE: &str = include_str!("../../launch/foxglove-layout.json");

/// The track colours, AUV by AUV (matplotlib's tab10, as the figures), then round again.
const COLOURS: [&str; 10] = [
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
    "#bcbd22", "#17becf",
];

fn bad_template(what: &str) -> ReportError {
    ReportError::Serialise {
        what: "the Foxglove layout",
        message: format!("launch/foxglove-layout.json: {what}"),
    }
}

/// Whether `topic` is one of AUV `i`'s own (`/auv{i}/...`), but AUV 0's P_D map, which is
/// the run's one map.
fn per_auv(topic: &str) -> bool {
    topic
        .strip_prefix("/auv")
        .and_then(|rest| rest.split_once('/'))
        .is_some_and(|(id, what)| id.parse::<u32>().is_ok() && what != "pd_map")
}

/// The layout of a run of `scenario`, as pretty JSON.
pub fn layout(scenario: &Scenario) -> Result<String> {
    let mut layout: Value =
        serde_json::from_str(TEMPLATE).map_err(|e| bad_template(&e.to_string()))?;
    let fleet = scenario.auvs.len();
    let panels = layout
        .get_mut("configById")
        .and_then(Value::as_object_mut)
        .ok_or_else(|| bad_template("no configById"))?;
    let three_d = panels
        .get_mut("3D!auvnet-area")
        .ok_or_else(|| bad_template("no 3D!auvnet-area panel"))?;
    let topics = three_d
        .get_mut("topics")
        .and_then(Value::as_object_mut)
        .ok_or_else(|| bad_template("the 3D panel has no topics"))?;
    // AUV 0's settings are the pattern of every AUV's.
    let pattern = |what: &str| -> Result<Value> {
        topics
            .get(&format!("/auv0/{what}"))
            .cloned()
            .ok_or_else(|| bad_template(&format!("no /auv0/{what} in the 3D panel")))
    };
    let (track, plan, particles) = (pattern("track")?, pattern("plan")?, pattern("particles")?);
    topics.retain(|topic, _| !per_auv(topic));
    for i in 0..fleet {
        let colour = format!("{}ff", COLOURS[i % COLOURS.len()]);
        let mut track = track.clone();
        track["gradient"] = json!([colour, colour]);
        topics.insert(format!("/auv{i}/track"), track);
        topics.insert(format!("/auv{i}/plan"), plan.clone());
        // One replica's cloud shown at a time (they overlap): AUV 0's.
        let mut particles = particles.clone();
        particles["visible"] = json!(i == 0);
        topics.insert(format!("/auv{i}/particles"), particles);
    }
    let area = scenario.area;
    let centre = [
        (area.x_min_m + area.x_max_m) / 2.0,
        (area.y_min_m + area.y_max_m) / 2.0,
    ];
    let longer = area.width_m().max(area.height_m());
    three_d["cameraState"]["targetOffset"] = json!([centre[0], centre[1], 0]);
    three_d["cameraState"]["distance"] = json!(1.6 * longer);
    let grid = &mut three_d["layers"]["grid"];
    grid["size"] = json!(longer);
    grid["position"] = json!([centre[0], centre[1], -2]);
    let paths = panels
        .get_mut("Plot!auvnet-presence")
        .and_then(|p| p.get_mut("paths"))
        .and_then(Value::as_array_mut)
        .ok_or_else(|| bad_template("no presence plot with paths"))?;
    let replica = |path: &Value| {
        path["value"]
            .as_str()
            .is_some_and(|v| v.starts_with("/presence.replicas."))
    };
    let line = paths
        .iter()
        .find(|p| replica(p))
        .cloned()
        .ok_or_else(|| bad_template("the presence plot has no replica's line"))?;
    let others: Vec<Value> = paths.iter().filter(|p| !replica(p)).cloned().collect();
    *paths = (0..fleet)
        .map(|i| {
            let mut path = line.clone();
            path["value"] = json!(format!("/presence.replicas.auv{i}"));
            path["label"] = json!(format!("AUV {i}"));
            path
        })
        .chain(others)
        .collect();
    let text = serde_json::to_string_pretty(&layout).map_err(|e| bad_template(&e.to_string()))?;
    Ok(text + "\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn topics(layout: &Value) -> Vec<String> {
        layout["configById"]["3D!auvnet-area"]["topics"]
            .as_object()
            .unwrap()
            .keys()
            .cloned()
            .collect()
    }

    /// The repository's file is the default scenario's layout: after a change to the
    /// generator, copy `DIR/foxglove-layout.json` of `auvnet run
    /// launch/scenarios/collab13.toml --out DIR` over it.
    #[test]
    fn the_repository_layout_is_the_default_scenarios() {
        let default = Scenario::default_collab13(&[]).unwrap();
        let made: Value = serde_json::from_str(&layout(&default).unwrap()).unwrap();
        let file: Value = serde_json::from_str(TEMPLATE).unwrap();
        assert_eq!(made, file);
    }

    #[test]
    fn a_layout_has_the_runs_auvs_and_no_others() {
        for fleet in [1usize, 2, 5, 12] {
            let scenario =
                Scenario::default_collab13(&[("fleet.size", &fleet.to_string())]).unwrap();
            assert_eq!(scenario.auvs.len(), fleet);
            let made: Value = serde_json::from_str(&layout(&scenario).unwrap()).unwrap();
            let topics = topics(&made);
            for i in 0..fleet + 1 {
                for what in ["track", "plan", "particles"] {
                    let topic = format!("/auv{i}/{what}");
                    assert_eq!(topics.contains(&topic), i < fleet, "{topic}, fleet {fleet}");
                }
            }
            assert!(topics.contains(&"/auv0/pd_map".to_owned()));
            let paths: Vec<&str> = made["configById"]["Plot!auvnet-presence"]["paths"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| p["value"].as_str().unwrap())
                .collect();
            let mut want: Vec<String> = (0..fleet)
                .map(|i| format!("/presence.replicas.auv{i}"))
                .collect();
            want.push("/declaration.declared".into());
            assert_eq!(paths, want);
            assert_eq!(
                made["configById"]["RosOut!auvnet-log"]["topicToRender"],
                "/log"
            );
        }
    }
}
