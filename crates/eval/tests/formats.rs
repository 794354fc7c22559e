//! CSV, NPY and labels files: exact round trips and clear errors on malformed input.

use mneme_eval::{EvalError, StreamLabels, read_csv, read_npy, write_csv, write_npy};
use proptest::prelude::*;

fn table() -> (Vec<String>, Vec<f64>, Vec<Vec<f64>>) {
    let names = vec!["a".to_string(), "b_rx".to_string(), "c".to_string()];
    let times = vec![0.0, 1.0 / 60.0, 2.0 / 60.0];
    let rows = vec![vec![1.0, -2.5e-17, 3.0], vec![0.1, 0.2, 0.3], vec![f64::MAX, f64::MIN_POSITIVE, -0.0]];
    (names, times, rows)
}

#[test]
fn csv_round_trips_exactly() {
    let (names, times, rows) = table();
    let mut buf = Vec::new();
    write_csv(&mut buf, &names, &times, &rows).unwrap();
    let t = read_csv(buf.as_slice()).unwrap();
    assert_eq!(t.channels, names);
    assert_eq!(t.times.as_deref(), Some(times.as_slice()));
    assert_eq!(t.rows, rows);
}

#[test]
fn csv_without_time_column_and_malformed_csv() {
    let t = read_csv("x,y\n1,2\n3,4\n".as_bytes()).unwrap();
    assert!(t.times.is_none());
    assert_eq!(t.rows, vec![vec![1.0, 2.0], vec![3.0, 4.0]]);
    let cases = [
        ("", "no header"),
        ("1,2\n3,4\n", "header"),
        ("time,x\n0,1\n1\n", "line 3"),
        ("time,x\n0,abc\n", "line 2, column 2"),
        ("time\n0\n", "no channels"),
    ];
    for (text, needle) in cases {
        let e = read_csv(text.as_bytes()).unwrap_err();
        assert!(matches!(e, EvalError::Format { .. }));
        assert!(e.to_string().contains(needle), "{text:?}: {e}");
    }
}

#[test]
fn npy_round_trips_and_rejects_malformed() {
    let (_, _, rows) = table();
    let mut buf = Vec::new();
    write_npy(&mut buf, &rows).unwrap();
    assert_eq!((buf.len() - 3 * 3 * 8) % 64, 0, "header padded to 64 bytes");
    assert_eq!(read_npy(buf.as_slice()).unwrap(), rows);
    for cut in [0, 5, 9, 20, buf.len() - 1] {
        assert!(read_npy(&buf[..cut]).is_err(), "cut at {cut}");
    }
    let mut wrong = buf.clone();
    let at = String::from_utf8_lossy(&wrong).find("<f8").unwrap();
    wrong[at + 1] = b'i';
    assert!(read_npy(wrong.as_slice()).unwrap_err().to_string().contains("dtype"));
}

#[test]
fn npy_reads_float32() {
    // A float32 (2, 2) array as numpy writes it.
    let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 2), }";
    let mut h = header.to_string();
    h.push_str(&" ".repeat(64 - (10 + h.len() + 1) % 64));
    h.push('\n');
    let mut buf = b"\x93NUMPY\x01\x00".to_vec();
    buf.extend_from_slice(&(h.len() as u16).to_le_bytes());
    buf.extend_from_slice(h.as_bytes());
    for v in [1.5f32, -2.0, 0.25, 8.0] {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    assert_eq!(read_npy(buf.as_slice()).unwrap(), vec![vec![1.5, -2.0], vec![0.25, 8.0]]);
}

#[test]
fn labels_are_validated() {
    let good = r#"{"rate":60.0,"frames":3,"channels":["a"],"label_names":["x","y"],"labels":[0,0,1],
        "boundaries":[2],"boundary_times":[0.0333],"segments":[],
        "config":{"rate":60.0,"blend":0.4,"min_cycles":1,"max_cycles":1,"warp":0.0,"noise":0.0,"seed":0}}"#;
    StreamLabels::from_json(good).unwrap();
    assert!(StreamLabels::from_json(&good.replace("[0,0,1]", "[0,1]")).is_err());
    assert!(StreamLabels::from_json(&good.replace("[0,0,1]", "[0,0,5]")).is_err());
    assert!(StreamLabels::from_json(&good.replace("\"boundaries\":[2]", "\"boundaries\":[7]")).is_err());
    assert!(StreamLabels::from_json("{").is_err());
}

proptest! {
    #[test]
    fn any_finite_table_round_trips(rows in prop::collection::vec(prop::collection::vec(-1e300f64..1e300, 4), 1..20)) {
        let names: Vec<String> = (0..4).map(|i| format!("c{i}")).collect();
        let times: Vec<f64> = (0..rows.len()).map(|i| i as f64 * 0.01).collect();
        let mut csv = Vec::new();
        write_csv(&mut csv, &names, &times, &rows).unwrap();
        prop_assert_eq!(read_csv(csv.as_slice()).unwrap().rows, rows.clone());
        let mut npy = Vec::new();
        write_npy(&mut npy, &rows).unwrap();
        prop_assert_eq!(read_npy(npy.as_slice()).unwrap(), rows);
    }
}
