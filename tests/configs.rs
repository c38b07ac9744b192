//! Every shipped config parses into the components' structs, with no unknown keys.

use dpail_algo::DpailConfig;
use dpail_data::demos::MazeDemoConfig;
use dpail_model::ModelConfig;

#[test]
fn shipped_configs_parse() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/configs");
    let mut seen = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let table: toml::Table = std::fs::read_to_string(&path).unwrap().parse().unwrap();
        let section = |k: &str| {
            table
                .get(k)
                .cloned()
                .unwrap_or_else(|| panic!("{}: no [{k}]", path.display()))
        };
        let demos: MazeDemoConfig = section("demos").try_into().unwrap();
        let model: ModelConfig = section("model").try_into().unwrap();
        let _: DpailConfig = section("dpail").try_into().unwrap();
        // The whole file as the launcher reads it, every section and field known.
        dpail_config::RunConfig::load(&path, &[]).unwrap();
        model.validate().unwrap();
        // A config that names a dataset ships it (a fresh clone trains with nothing else).
        let dataset = table["learner"]["dataset"].as_str().unwrap_or_default();
        if !dataset.is_empty() {
            let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(dataset);
            assert!(
                p.is_file(),
                "{}: {dataset} is not in the repository",
                path.display()
            );
        }
        let spec = dpail_env::spec_of(&demos.env).unwrap();
        assert_eq!(
            (model.obs_dim, model.act_dim),
            (spec.obs_dim, spec.act_dim),
            "{}",
            path.display()
        );
        seen += 1;
    }
    assert!(seen >= 2, "expected the maze configs");
}
