//! Any bytes as a cannelloni datagram. Oracle: no panic; the accepted frames re-encode and
//! decode to the same frames; decode_into agrees with the iterator.
#![no_main]

use drivers::CanFrame;
use drivers::tunnel;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(dg) = tunnel::decode(data) else { return };
    let mut ok = [CanFrame::new_standard(0, &[]).unwrap(); 256];
    let mut n = 0;
    let mut errors = 0;
    for item in dg.frames() {
        match item {
            Ok(f) if n < ok.len() => {
                ok[n] = f;
                n += 1;
            }
            Ok(_) => errors += 1,
            Err(_) => errors += 1,
        }
    }
    let mut out = [CanFrame::new_standard(0, &[]).unwrap(); 256];
    let s = tunnel::decode_into(data, &mut out).unwrap();
    assert_eq!(s.decoded, n);
    assert_eq!(s.skipped, errors);
    assert_eq!(&out[..n], &ok[..n]);
    let mut buf = [0u8; 256 * tunnel::MAX_FRAME_LEN + tunnel::HEADER_LEN];
    let len = tunnel::encode(dg.seq(), &ok[..n], &mut buf).unwrap();
    let again = tunnel::decode(&buf[..len]).unwrap();
    assert_eq!(usize::from(again.count()), n);
    for (a, b) in again.frames().zip(&ok[..n]) {
        assert_eq!(a.unwrap(), *b);
    }
});
