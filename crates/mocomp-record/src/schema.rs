//! The JSON schemas of the JSON channels, all in one place: each lists the
//! fields its messages carry (names, JSON types, units in the description),
//! so viewers such as Foxglove show and plot them by name. Every float may be
//! `null` (serde writes a NaN as `null`; optional values are `null` when
//! absent). `tests/recording.rs` checks every message a run writes against
//! its channel's schema.

use crate::topics;

/// A `number` that may be `null` (JSON has no NaN).
macro_rules! num {
    ($d:literal) => {
        concat!(r#"{"type":["number","null"],"description":""#, $d, r#""}"#)
    };
}

macro_rules! tip_position {
    () => {
        concat!(
    r#"{"type":["object","null"],"description":"robot reading, lab/OCT frame, z downward","properties":{"t_s":"#,
    num!("s"),
    r#","x_um":"#,
    num!("um"),
    r#","z_um":"#,
    num!("um, downward"),
    r#"}}"#
)
    };
}

macro_rules! tip_velocity {
    () => {
        concat!(
    r#"{"type":["object","null"],"description":"commanded tip velocity, OCT frame, z downward","properties":{"vx_mm_per_s":"#,
    num!("mm/s"),
    r#","vz_mm_per_s":"#,
    num!("mm/s, downward"),
    r#"}}"#
)
    };
}

macro_rules! scan_measurement {
    () => {
        concat!(
    r#"{"type":"object","description":"what the pipeline measured in one B5-scan","properties":{"#,
    r#""seq":{"type":"integer"},"t_mid_s":"#,
    num!("s"),
    r#","ilm_median_um":"#,
    num!("median ILM depth, um"),
    r#","ilm_points":{"type":"integer"},"ilm_coverage":"#,
    num!("fraction of A-scans with an ILM point"),
    r#","rpe_coverage":"#,
    num!("fraction of A-scans with an RPE point"),
    r#","needle_points":{"type":"integer"},"#,
    r#""tip":{"type":["object","null"],"properties":{"x_um":"#,
    num!("um"),
    r#","z_um":"#,
    num!("um"),
    r#","inliers":{"type":"integer"},"slope_dx_dz":"#,
    num!("lateral over axial"),
    r#"}},"ilm_under_tip_um":"#,
    num!("um"),
    r#","rpe_under_tip_um":"#,
    num!("um"),
    r#","relative_depth":"#,
    num!("0 ILM, 1 RPE"),
    r#","retina":{"type":"object","description":"per-B-scan retinal displacement","properties":{"#,
    r#""n":{"type":"integer"},"#,
    r#""t_s":{"type":"array","items":{"type":["number","null"]}},"#,
    r#""dz_um":{"type":"array","items":{"type":["number","null"]}},"#,
    r#""columns":{"type":"array","items":{"type":"integer"}}}}"#,
    r#"}}"#
)
    };
}

/// `/mocomp/b5scan`: which five images form a B5-scan, which were recorded.
pub const B5SCAN: &str = concat!(
    r#"{"title":"mocomp/B5Scan","type":"object","additionalProperties":false,"properties":{"#,
    r#""trial":{"type":"integer"},"seq":{"type":"integer"},"t_start_s":"#,
    num!("s"),
    r#","t_end_s":"#,
    num!("s"),
    r#","t_bscan_s":{"type":"array","description":"acquisition time of each B-scan, s","items":{"type":["number","null"]}},"#,
    r#""images":{"type":"array","description":"which B-scans (indices into t_bscan_s) were recorded on /oct_b_scan, in order: all five, the middle one or none (the recording's B-scan policy)","items":{"type":"integer"}}"#,
    r#"}}"#
);

/// `/mocomp/loop`: every call of the command loop, tagged by `event`
/// (`trial_start`, `engage`, `scan`, `bscan`, `tick`, `end_step`,
/// `end_injection`, `supervisor`); each event carries a subset of the fields.
pub const LOOP_EVENT: &str = concat!(
    r#"{"title":"mocomp/LoopEvent","type":"object","additionalProperties":false,"required":["event"],"properties":{"#,
    r#""event":{"type":"string","enum":["trial_start","engage","scan","bscan","tick","end_step","end_injection","supervisor"]},"#,
    r#""trial":{"type":"integer"},"t_s":"#,
    num!("loop time, s"),
    r#","seed":{"type":"integer","description":"trial_start: the trial's seed"},"#,
    r#""tool_axis":{"type":"array","description":"trial_start: unit insertion axis (x, z)","items":{"type":["number","null"]}},"#,
    r#""seq":{"type":"integer","description":"B5-scan sequence number"},"#,
    r#""robot":"#,
    tip_position!(),
    r#","tampered":{"type":"boolean","description":"scan: labels altered by fault injection"},"#,
    r#""measurement":"#,
    scan_measurement!(),
    r#","command":"#,
    tip_velocity!(),
    r#","predicted_um":"#,
    num!("predicted retinal displacement, um, downward"),
    r#","b":{"type":"integer","description":"bscan: slot in its B5-scan"},"sample_t_s":"#,
    num!("bscan: the sample's time, s"),
    r#","dz_um":"#,
    num!("bscan: retinal displacement, um"),
    r#","stop":{"type":"boolean"},"aborted":{"type":"boolean"},"#,
    r#""reason":{"type":"string","description":"supervisor: the rule that fired"}"#,
    r#"}}"#
);

/// `/mocomp/measurement`: a compact per-scan summary.
pub const MEASUREMENT: &str = concat!(
    r#"{"title":"mocomp/Measurement","type":"object","additionalProperties":false,"properties":{"#,
    r#""trial":{"type":"integer"},"seq":{"type":"integer"},"t_s":"#,
    num!("s"),
    r#","ilm_median_um":"#,
    num!("median ILM depth, um"),
    r#","ilm_coverage":"#,
    num!("fraction"),
    r#","rpe_coverage":"#,
    num!("fraction"),
    r#","needle_points":{"type":"integer"},"tip_distance_um":"#,
    num!("tip to ILM, um, positive above"),
    r#","relative_depth":"#,
    num!("0 ILM, 1 RPE"),
    r#","command_mm_per_s":"#,
    num!("Z command, mm/s, downward"),
    r#","predicted_retina_um":"#,
    num!("um, downward"),
    r#"}}"#
);

/// `/mocomp/supervisor`: interventions with their reason.
pub const SUPERVISOR: &str = concat!(
    r#"{"title":"mocomp/Supervisor","type":"object","additionalProperties":false,"properties":{"#,
    r#""event":{"type":"string","enum":["supervisor"]},"trial":{"type":"integer"},"t_s":"#,
    num!("s"),
    r#","reason":{"type":"string"}"#,
    r#"}}"#
);

/// `/mocomp/truth`: the twin's ground truth.
pub const TRUTH: &str = concat!(
    r#"{"title":"mocomp/Truth","type":"object","additionalProperties":false,"properties":{"#,
    r#""trial":{"type":"integer"},"t_s":"#,
    num!("simulated s"),
    r#","phase":{"type":"string","enum":["warmup","hold","insert","inject","done"]},"#,
    r#""stage_z_um":"#,
    num!("um"),
    r#","retina_z_um":"#,
    num!("ILM under the tip, lab frame, downward, um"),
    r#","needle_tip_z_um":"#,
    num!("um"),
    r#","distance_um":"#,
    num!("tip to ILM, um, positive above"),
    r#","distance_error_um":"#,
    num!("um"),
    r#","relative_depth":"#,
    num!("0 ILM, 1 RPE"),
    r#","command_mm_per_s":"#,
    num!("Z command in force, mm/s"),
    r#","scan_seq":{"type":["integer","null"]},"ilm_measured_um":"#,
    num!("um"),
    r#"}}"#
);

/// (schema name, topic, schema) of every JSON channel.
pub const JSON_CHANNELS: [(&str, &str, &str); 5] = [
    ("mocomp/B5Scan", topics::B5SCAN, B5SCAN),
    ("mocomp/LoopEvent", topics::LOOP, LOOP_EVENT),
    ("mocomp/Measurement", topics::MEASUREMENT, MEASUREMENT),
    ("mocomp/Supervisor", topics::SUPERVISOR, SUPERVISOR),
    ("mocomp/Truth", topics::TRUTH, TRUTH),
];

/// The schema of a JSON topic.
pub fn for_topic(topic: &str) -> Option<&'static str> {
    JSON_CHANNELS
        .iter()
        .find(|(_, t, _)| *t == topic)
        .map(|(_, _, s)| *s)
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_schema_is_json_with_properties() {
        for (name, topic, s) in super::JSON_CHANNELS {
            let v: serde_json::Value =
                serde_json::from_str(s).unwrap_or_else(|e| panic!("{name}: {e}\n{s}"));
            assert_eq!(v["title"], name, "{topic}");
            assert!(v["properties"].as_object().is_some_and(|p| !p.is_empty()));
        }
    }
}
