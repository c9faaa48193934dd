//! .npy readers (f32 and u8, any rank): never panic, never allocate past the data.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    for ndim in 1..=3 {
        let _ = geom::io::decode_npy_f32(data, "fuzz.npy", ndim);
        let _ = geom::io::decode_npy_u8(data, "fuzz.npy", ndim);
    }
});
