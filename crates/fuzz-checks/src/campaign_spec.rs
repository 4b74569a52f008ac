//! `CampaignSpec::from_toml_str` and `validate` on arbitrary text, with a base
//! directory that does not exist. A spec that validates must survive both
//! ways the cluster carries it: JSON (the coordinator's stored record) and
//! the protobuf wire (submit), each giving back an equal spec that validates
//! again; and it must build its optimisers, one per chain and population.

use std::path::{Component, Path};

use prost::Message;
use twintune_campaign::CampaignSpec;
use twintune_proto::pb;

/// GA members a spec may ask for before `optimizers()` is skipped: validate
/// does not bound `ga.population_size`, and every population draws all of its
/// members up front (up to 4e9 each), which aborts on out-of-memory rather
/// than failing (reported; the fix belongs in campaign or optim).
const MAX_GA_MEMBERS: u64 = 1_000_000;

/// Whether a path in the file could leave the nonexistent base directory
/// (absolute, or through `..`): reading /dev/zero or a real file would make
/// the run hang or depend on the machine, so such inputs are skipped.
fn escapes_base(value: Option<&toml::Value>) -> bool {
    match value {
        Some(toml::Value::String(p)) => Path::new(p)
            .components()
            .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir)),
        _ => false,
    }
}

/// The property check on one input: returns, or panics naming what broke.
pub fn check(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(table) = text.parse::<toml::Table>() {
        let reference_path = table
            .get("reference")
            .and_then(|r| r.as_table())
            .and_then(|r| r.get("path"));
        if escapes_base(table.get("crystal")) || escapes_base(reference_path) {
            return;
        }
    }
    let Ok(spec) = CampaignSpec::from_toml_str(text, "fuzz.toml", Path::new("/nonexistent")) else {
        return;
    };
    if spec.validate().is_err() {
        return;
    }

    let json = serde_json::to_string(&spec).expect("a valid spec serialises to json");
    let back: CampaignSpec = serde_json::from_str(&json)
        .unwrap_or_else(|e| panic!("a valid spec does not read back from its json: {e}\n{json}"));
    back.validate()
        .unwrap_or_else(|e| panic!("json round trip no longer validates: {e}\n{json}"));
    assert_eq!(back, spec, "json round trip changed the spec\n{json}");

    let wire = pb::CampaignSpec::try_from(&spec)
        .unwrap_or_else(|e| panic!("a valid spec does not convert to the wire: {e}"));
    let decoded = pb::CampaignSpec::decode(wire.encode_to_vec().as_slice())
        .expect("the wire message decodes");
    let back = CampaignSpec::try_from(decoded)
        .unwrap_or_else(|e| panic!("a valid spec does not convert back from the wire: {e}"));
    back.validate()
        .unwrap_or_else(|e| panic!("wire round trip no longer validates: {e}"));
    assert_eq!(back, spec, "wire round trip changed the spec");

    if spec.populations as u64 * spec.ga.population_size as u64 <= MAX_GA_MEMBERS {
        let optimizers = spec
            .optimizers()
            .unwrap_or_else(|e| panic!("a valid spec does not build its optimizers: {e}"));
        assert_eq!(optimizers.len(), (spec.chains + spec.populations) as usize);
    }
}
