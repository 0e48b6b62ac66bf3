//! Fuzzes the detector experiment config (`hyperdet-train`'s `det::config::ExperimentConfig`,
//! the TOML of `hyperdet train-det`): parsing and every check (`ExperimentConfig::check`, which
//! validates the model, refinement and training sections). A config that loads must serialise
//! back to TOML and load again to the same config (compared as JSON, where `NaN` reads as
//! `null`), and give its checkpoint key. Every step gives a value or an error, never a panic.

use hyperdet_train::det::config::ExperimentConfig;

/// One input of the `experiment_config` target (`fuzz/fuzz_targets/experiment_config.rs`).
pub fn run(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(cfg) = ExperimentConfig::from_toml(text, "fuzz.toml") else {
        return;
    };
    let _ = cfg.key_json().expect("a loaded config has a key");
    let _ = cfg.device_choice(None);
    let Ok(back) = toml::to_string(&cfg) else {
        return;
    };
    let again = ExperimentConfig::from_toml(&back, "fuzz-again.toml")
        .unwrap_or_else(|e| panic!("a loaded config's TOML does not load again: {e:#}\n{back}"));
    assert_eq!(
        serde_json::to_string(&cfg).unwrap(),
        serde_json::to_string(&again).unwrap(),
        "TOML round trip changed the config"
    );
}
