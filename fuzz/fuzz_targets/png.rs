//! PNG images (renders, masks, imported captures): never panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = geom::io::decode_png(data, "fuzz.png");
});
