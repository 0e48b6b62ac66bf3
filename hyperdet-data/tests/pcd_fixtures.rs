//! PCD files written by an independent writer (pypcd4, `tools/devkit/make_pcd_fixtures.py`),
//! every scalar type, COUNT 3 and organised clouds, in all three encodings: this project must
//! read exactly the values pypcd4 reads back (`fixtures/pypcd4/expected.json`).

use hyperdet_data::pcd::{ColumnData, read_pcd};
use serde_json::Value;

#[test]
fn reads_pypcd4_files_exactly() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pypcd4");
    let expected: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    let mut checked = 0;
    for (file, exp) in expected.as_object().unwrap() {
        let t = read_pcd(&dir.join(file)).unwrap();
        assert_eq!(t.width as u64, exp["width"].as_u64().unwrap(), "{file}");
        assert_eq!(t.height as u64, exp["height"].as_u64().unwrap(), "{file}");
        for (name, values) in exp["fields"].as_object().unwrap() {
            let c = t
                .column(name)
                .unwrap_or_else(|| panic!("{file}: no field {name}"));
            let values = values.as_array().unwrap();
            assert_eq!(c.data.len(), values.len(), "{file} {name}");
            for (i, v) in values.iter().enumerate() {
                match (&c.data, v) {
                    (ColumnData::F32(d), Value::String(s)) => {
                        assert_eq!(d[i] as f64, s.parse::<f64>().unwrap(), "{file} {name}[{i}]")
                    }
                    (ColumnData::F64(d), Value::String(s)) => {
                        assert_eq!(d[i], s.parse::<f64>().unwrap(), "{file} {name}[{i}]")
                    }
                    (ColumnData::I64(d), Value::Number(n)) => {
                        assert_eq!(d[i], n.as_i64().unwrap(), "{file} {name}[{i}]")
                    }
                    (ColumnData::U64(d), Value::Number(n)) => {
                        assert_eq!(d[i], n.as_u64().unwrap(), "{file} {name}[{i}]")
                    }
                    (other, Value::Number(n)) => {
                        assert_eq!(other.get_f64(i), n.as_f64().unwrap(), "{file} {name}[{i}]")
                    }
                    (other, v) => panic!("{file} {name}: unexpected {:?} vs {v}", other.kind()),
                }
                checked += 1;
            }
        }
    }
    assert!(checked > 2000, "{checked}");
}
