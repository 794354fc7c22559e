//! Scratch: snapshot speed on a memory JSON file.
fn main() {
    let path = std::env::args().nth(1).expect("memory.json");
    let m: mneme_learner::Memory = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let mut cbor = Vec::new();
        ciborium::into_writer(&m, &mut cbor).unwrap();
        let t_cbor = t.elapsed();
        let t = std::time::Instant::now();
        let bytes = mneme_mcap::encode_snapshot(&m).unwrap();
        let t_enc = t.elapsed();
        let t = std::time::Instant::now();
        let back = mneme_mcap::decode_snapshot(&bytes).unwrap();
        let t_dec = t.elapsed();
        let t = std::time::Instant::now();
        let _: mneme_learner::Memory = ciborium::from_reader(&cbor[..]).unwrap();
        let t_cdec = t.elapsed();
        assert_eq!(serde_json::to_string(&back).unwrap(), serde_json::to_string(&m).unwrap());
        println!(
            "cbor {} B in {:?}, decode {:?}; snapshot {} B: encode {:?} decode {:?}",
            cbor.len(),
            t_cbor,
            t_cdec,
            bytes.len(),
            t_enc,
            t_dec
        );
    }
}
