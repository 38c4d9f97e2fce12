//! Awkward and hostile inputs: encodings real producers write, damaged files, interruptions.

mod common;

use arrow::datatypes::DataType;
use common::*;

#[test]
fn dictionary_encoded_and_large_string_ids_key_trajectories_as_their_plain_copy() {
    let dir = tempfile::tempdir().unwrap();
    let out = |name: &str| dir.path().join(name);
    // Minari-style fixtures have string ids ("ep-7", ...), D4RL-style ones int64 ids.
    for (layout, values) in [(Layout::Minari, DataType::Utf8), (Layout::D4rl, DataType::Int64)] {
        let batch = Fixture { layout, ..Fixture::new(vec![30, 55, 12, 80, 41]) }.batch();
        let plain = out("plain.parquet");
        write_batch(&plain, batch.clone());
        let layout_flag = if layout == Layout::Minari { "minari" } else { "d4rl" };
        poison(&plain, &out("plain-out.parquet"), &["--seed", "5", "--layout", layout_flag, "--force"]).success();
        let expected = vectors(&read(&out("plain-out.parquet")), "actions");
        assert_ne!(expected, vectors(&batch, "actions"), "the plain copy was poisoned");
        let mut encodings: Vec<DataType> = [DataType::Int8, DataType::Int32, DataType::UInt16, DataType::Int64]
            .into_iter()
            .map(|key| DataType::Dictionary(Box::new(key), Box::new(values.clone())))
            .collect();
        if values == DataType::Utf8 {
            encodings.extend([DataType::LargeUtf8, DataType::Utf8View]);
        }
        for encoding in encodings {
            let ids = arrow::compute::cast(batch.column_by_name("episode_id").unwrap(), &encoding).unwrap();
            let encoded = out("encoded.parquet");
            write_batch(&encoded, with_column(&batch, "episode_id", ids));
            assert_eq!(read(&encoded).column_by_name("episode_id").unwrap().data_type(), &encoding, "the file keeps the encoding");
            poison(&encoded, &out("encoded-out.parquet"), &["--seed", "5", "--layout", layout_flag, "--force"]).success();
            let poisoned = read(&out("encoded-out.parquet"));
            assert_eq!(vectors(&poisoned, "actions"), expected, "{encoding} ids poison as the plain {values} ids do");
            assert_eq!(poisoned.column_by_name("episode_id").unwrap().data_type(), &encoding, "the id column is written back as it was");
        }
    }
}
