#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    panoloc::fuzzing::upload_reader(data);
});
