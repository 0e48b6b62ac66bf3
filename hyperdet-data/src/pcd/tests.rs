//! PCD tests: round trips (property-based), cross-checks against the independent `pcd-rs`
//! reader/writer, and every kind of bad input.

use super::*;
use proptest::prelude::*;

const ENCODINGS: [DataEncoding; 3] = [
    DataEncoding::Ascii,
    DataEncoding::Binary,
    DataEncoding::BinaryCompressed,
];

fn col(name: &str, count: usize, data: ColumnData) -> Column {
    Column {
        name: name.into(),
        count,
        data,
    }
}

fn lidar_like(n: usize) -> PointTable {
    let f = |k: f32| ColumnData::F32((0..n).map(|i| (i as f32 * 0.37 + k).sin() * 50.0).collect());
    PointTable::unorganized(
        n,
        vec![
            col("x", 1, f(0.0)),
            col("y", 1, f(1.0)),
            col("z", 1, f(2.0)),
            col(
                "intensity",
                1,
                ColumnData::F32((0..n).map(|i| (i % 255) as f32).collect()),
            ),
            col(
                "timestamp",
                1,
                ColumnData::U64(
                    (0..n)
                        .map(|i| 1_700_000_000_000_000 + i as u64 * 7)
                        .collect(),
                ),
            ),
        ],
    )
}

fn arb_column(n: usize) -> impl Strategy<Value = Column> {
    let name = "[a-z_][a-z0-9_]{0,8}";
    (name, 1usize..4, 0usize..10).prop_flat_map(move |(name, count, kind)| {
        let len = n * count;
        let data: BoxedStrategy<ColumnData> = match kind {
            0 => prop::collection::vec(any::<i8>(), len)
                .prop_map(ColumnData::I8)
                .boxed(),
            1 => prop::collection::vec(any::<i16>(), len)
                .prop_map(ColumnData::I16)
                .boxed(),
            2 => prop::collection::vec(any::<i32>(), len)
                .prop_map(ColumnData::I32)
                .boxed(),
            3 => prop::collection::vec(any::<i64>(), len)
                .prop_map(ColumnData::I64)
                .boxed(),
            4 => prop::collection::vec(any::<u8>(), len)
                .prop_map(ColumnData::U8)
                .boxed(),
            5 => prop::collection::vec(any::<u16>(), len)
                .prop_map(ColumnData::U16)
                .boxed(),
            6 => prop::collection::vec(any::<u32>(), len)
                .prop_map(ColumnData::U32)
                .boxed(),
            7 => prop::collection::vec(any::<u64>(), len)
                .prop_map(ColumnData::U64)
                .boxed(),
            8 => prop::collection::vec(
                prop::num::f32::NORMAL | prop::num::f32::ZERO | prop::num::f32::SUBNORMAL,
                len,
            )
            .prop_map(ColumnData::F32)
            .boxed(),
            _ => prop::collection::vec(prop::num::f64::NORMAL | prop::num::f64::ZERO, len)
                .prop_map(ColumnData::F64)
                .boxed(),
        };
        data.prop_map(move |d| Column {
            name: name.clone(),
            count,
            data: d,
        })
    })
}

fn arb_table() -> impl Strategy<Value = PointTable> {
    (0usize..40, 1usize..5, 1usize..3).prop_flat_map(|(w, ncols, h)| {
        prop::collection::vec(arb_column(w * h), ncols).prop_map(move |mut cols| {
            // Field names must be unique.
            for (i, c) in cols.iter_mut().enumerate() {
                c.name = format!("{}{i}", c.name);
            }
            PointTable {
                width: w,
                height: h,
                viewpoint: [1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0],
                columns: cols,
            }
        })
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn round_trip_every_encoding(t in arb_table()) {
        for enc in ENCODINGS {
            let bytes = encode_pcd(&t, enc).unwrap();
            let back = parse_pcd(&bytes).unwrap();
            prop_assert_eq!(&back, &t, "encoding {:?}", enc);
        }
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
        let _ = parse_pcd(&bytes);
    }

    #[test]
    fn damaged_files_never_panic(t in arb_table(), cut in 0usize..2000, flip in 0usize..2000, byte in any::<u8>()) {
        for enc in ENCODINGS {
            let mut bytes = encode_pcd(&t, enc).unwrap();
            if !bytes.is_empty() {
                let i = flip % bytes.len();
                bytes[i] ^= byte;
            }
            let _ = parse_pcd(&bytes);
            bytes.truncate(cut.min(bytes.len()));
            let _ = parse_pcd(&bytes);
        }
    }
}

#[test]
fn incompressible_data_round_trips() {
    // Pseudo-random bytes: the LZF compressor gives up and the literal-run fallback is used.
    let mut s = 0x1234_5678_u64;
    let v: Vec<u8> = (0..4099)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s as u8
        })
        .collect();
    let t = PointTable::unorganized(v.len(), vec![col("noise", 1, ColumnData::U8(v))]);
    let back = parse_pcd(&encode_pcd(&t, DataEncoding::BinaryCompressed).unwrap()).unwrap();
    assert_eq!(back, t);
}

/// Our writer -> pcd-rs reader, for every encoding.
#[test]
fn pcd_rs_reads_what_we_write() {
    let t = lidar_like(1000);
    for enc in ENCODINGS {
        let bytes = encode_pcd(&t, enc).unwrap();
        let reader = pcd_rs::DynReader::from_bytes(&bytes).unwrap();
        let recs: Vec<pcd_rs::DynRecord> = reader.collect::<Result<_, _>>().unwrap();
        assert_eq!(recs.len(), 1000, "{enc:?}");
        let xs = t.column_f32("x").unwrap();
        let ts = t.column_u64("timestamp").unwrap();
        for (i, r) in recs.iter().enumerate() {
            match (&r.0[0], &r.0[4]) {
                (pcd_rs::Field::F32(x), pcd_rs::Field::U64(tt)) => {
                    assert_eq!(x[0], xs[i]);
                    assert_eq!(tt[0], ts[i]);
                }
                other => panic!("unexpected fields {other:?}"),
            }
        }
    }
}

/// pcd-rs writer -> our reader, for every encoding.
#[test]
fn we_read_what_pcd_rs_writes() {
    use pcd_rs::{DataKind, DynRecord, DynWriter, Field, Schema, ValueKind, WriterInit};
    let d = tempfile::tempdir().unwrap();
    for (kind, enc) in [
        (DataKind::Ascii, "ascii"),
        (DataKind::Binary, "binary"),
        (DataKind::BinaryCompressed, "compressed"),
    ] {
        let path = d.path().join(format!("{enc}.pcd"));
        let schema = vec![
            ("rcs", ValueKind::F32, 1),
            ("ids", ValueKind::U16, 2),
            ("x", ValueKind::F64, 1),
        ];
        let mut w: DynWriter<_> = WriterInit {
            width: 50,
            height: 1,
            viewpoint: Default::default(),
            data_kind: kind,
            schema: Some(Schema::from_iter(schema)),
            version: None,
        }
        .create(&path)
        .unwrap();
        for i in 0..50u16 {
            w.push(&DynRecord(vec![
                Field::F32(vec![i as f32 * 0.5]),
                Field::U16(vec![i, 1000 - i]),
                Field::F64(vec![-(i as f64) / 3.0]),
            ]))
            .unwrap();
        }
        w.finish().unwrap();
        let t = read_pcd(&path).unwrap();
        assert_eq!(t.len(), 50);
        assert_eq!(t.column_f32("rcs").unwrap()[7], 3.5);
        match &t.column("ids").unwrap().data {
            ColumnData::U16(v) => assert_eq!(&v[14..16], &[7, 993]),
            o => panic!("{o:?}"),
        }
        let x = match &t.column("x").unwrap().data {
            ColumnData::F64(v) => v[9],
            o => panic!("{o:?}"),
        };
        // ascii goes through pcd-rs's float formatting; binary is exact.
        assert!((x + 3.0).abs() < 1e-6, "{enc}: {x}");
    }
}

#[test]
fn organised_cloud_and_any_field_order() {
    let text = "VERSION .7\nFIELDS rcs z extra x y vrel_z vrel_y vrel_x\nSIZE 4 4 1 4 4 4 4 4\nTYPE F F U F F F F F\n\
                COUNT 1 1 3 1 1 1 1 1\nWIDTH 2\nHEIGHT 2\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA ascii\n\
                1 2 0 0 0 3 4 5 6 7\n8 9 1 1 1 10 11 12 13 14\n0 0 0 0 0 3 0 0 0 0\n-5 1 0 0 0 1e1 nan 0 0 0\n";
    let t = parse_pcd(text.as_bytes()).unwrap();
    assert_eq!((t.width, t.height, t.len()), (2, 2, 4));
    let (cloud, dropped) = RadarCloud::from_table(&t, NonFinite::Drop).unwrap();
    assert_eq!(dropped, 1);
    assert_eq!(
        cloud.points[0],
        RadarPoint {
            xyz: [3.0, 4.0, 2.0],
            vrel: [7.0, 6.0, 5.0],
            rcs: 1.0
        }
    );
    let e = RadarCloud::from_table(&t, NonFinite::Reject)
        .unwrap_err()
        .to_string();
    assert!(e.contains("\"y\"") && e.contains("point 3"), "{e}");
}

#[test]
fn doppler_is_radial_component() {
    let p = RadarPoint {
        xyz: [3.0, 4.0, 0.0],
        vrel: [1.0, 0.0, 0.0],
        rcs: 0.0,
    };
    assert!((p.doppler() - 0.6).abs() < 1e-6);
    assert_eq!(RadarPoint::default().doppler(), 0.0);
}

fn write_tmp(bytes: &[u8]) -> (tempfile::TempDir, std::path::PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("RADAR_LEFT_FRONT_1.pcd");
    std::fs::write(&p, bytes).unwrap();
    (d, p)
}

fn err_of(bytes: &[u8]) -> String {
    let (_d, p) = write_tmp(bytes);
    let e = match read_pcd(&p) {
        Ok(t) => panic!("expected an error, decoded {} points", t.len()),
        Err(e) => e.to_string(),
    };
    assert!(
        e.contains("RADAR_LEFT_FRONT_1.pcd"),
        "error does not name the file: {e}"
    );
    e
}

#[test]
fn truncated_files_are_errors_naming_the_file() {
    let t = lidar_like(500);
    for enc in ENCODINGS {
        let bytes = encode_pcd(&t, enc).unwrap();
        let e = err_of(&bytes[..bytes.len() - 11]);
        assert!(
            e.contains("truncated") || e.contains("corrupt") || e.contains("ascii"),
            "{enc:?}: {e}"
        );
        let e = err_of(&bytes[..40]);
        assert!(e.contains("truncated") || e.contains("header"), "{e}");
    }
}

#[test]
fn corrupt_lzf_stream_is_an_error() {
    let t = lidar_like(500);
    let mut bytes = encode_pcd(&t, DataEncoding::BinaryCompressed).unwrap();
    let start = bytes
        .windows(22)
        .position(|w| w == b"DATA binary_compressed")
        .unwrap()
        + 23
        + 8;
    for b in &mut bytes[start..start + 64] {
        *b = 0xff;
    }
    let e = err_of(&bytes);
    assert!(e.contains("corrupt"), "{e}");
}

#[test]
fn header_errors() {
    let e = err_of(b"VERSION .7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n");
    assert!(e.contains("FIELDS has 3 names but SIZE has 2"), "{e}");
    let e =
        err_of(b"VERSION .7\nFIELDS x\nSIZE 4\nTYPE F\nWIDTH 1\nPOINTS 1\nDATA binary_packed\n");
    assert!(
        e.contains("unsupported DATA encoding \"binary_packed\""),
        "{e}"
    );
    let e = err_of(b"VERSION .7\nFIELDS x\nSIZE 3\nTYPE F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1\n");
    assert!(e.contains("unsupported TYPE F with SIZE 3"), "{e}");
    let e =
        err_of(b"VERSION .7\nFIELDS x\nSIZE 4\nTYPE F\nWIDTH 2\nPOINTS 3\nDATA ascii\n1\n2\n3\n");
    assert!(e.contains("POINTS 3 differs"), "{e}");
    let e =
        err_of(b"VERSION .7\nFIELDS x\nSIZE 4\nTYPE F\nWIDTH 2\nPOINTS 2\nDATA ascii\n1\nbanana\n");
    assert!(e.contains("line 2") && e.contains("banana"), "{e}");
    let e = err_of(b"VERSION .7\nFIELDS x\nSIZE 4\nTYPE F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2\n");
    assert!(e.contains("more than 1 values"), "{e}");
    let e = err_of(b"VERSION .7\nFIELDS x\nSIZE 4\nTYPE F\nWIDTH 1\nPOINTS 1\n");
    assert!(e.contains("no DATA line"), "{e}");
    let e = err_of(b"VERSION .7\nFIELDS x\nSIZE 4\nTYPE F\nWIDTH 18446744073709551615\nHEIGHT 2\nDATA binary\n");
    assert!(e.contains("overflows"), "{e}");
    // A header claiming a huge cloud over a tiny body fails before allocating it.
    let e = err_of(b"VERSION .7\nFIELDS x\nSIZE 8\nTYPE F\nWIDTH 4000000000\nPOINTS 4000000000\nDATA binary\nabc");
    assert!(e.contains("truncated"), "{e}");
}

#[test]
fn missing_fields_and_non_finite_lidar() {
    let t = PointTable::unorganized(1, vec![col("x", 1, ColumnData::F32(vec![1.0]))]);
    let bytes = encode_pcd(&t, DataEncoding::Binary).unwrap();
    let (_d, p) = write_tmp(&bytes);
    let e = LidarCloud::read(&p, NonFinite::Reject)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("RADAR_LEFT_FRONT_1.pcd") && e.contains("field \"y\" missing"),
        "{e}"
    );
    let mut t = lidar_like(10);
    if let ColumnData::F32(v) = &mut t.columns[2].data {
        v[4] = f32::INFINITY;
    }
    let bytes = encode_pcd(&t, DataEncoding::BinaryCompressed).unwrap();
    let (_d, p) = write_tmp(&bytes);
    let e = LidarCloud::read(&p, NonFinite::Reject)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("RADAR_LEFT_FRONT_1.pcd") && e.contains("\"z\" of point 4") && e.contains("inf"),
        "{e}"
    );
    let (c, dropped) = LidarCloud::read(&p, NonFinite::Drop).unwrap();
    assert_eq!((c.len(), dropped), (9, 1));
    assert_eq!(c.to_table().len(), 9);
}

#[test]
fn missing_file_is_an_io_error_naming_it() {
    let e = read_pcd(std::path::Path::new("/nonexistent/x.pcd"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/x.pcd"), "{e}");
}
