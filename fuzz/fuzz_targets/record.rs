//! Node records as the store reads them: never panic on garbage.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = flow::store::parse_record(data, std::path::Path::new("fuzz/record.json"));
});
