//! The `[bus]` table shipped in configs/excavator-22t.toml parses (deny_unknown_fields), is
//! valid, and equals the contract defaults; bad tables fail with the field named.

use drivers::{BusConfig, BusMap};

fn bus_of(text: &str) -> Result<BusConfig, String> {
    let table: toml::Table = text.parse().map_err(|e| format!("{e}"))?;
    let bus = table.get("bus").ok_or("no [bus] table")?.clone();
    bus.try_into::<BusConfig>().map_err(|e| format!("{e}"))
}

#[test]
fn shipped_bus_table_is_the_default() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../configs/excavator-22t.toml"
    ))
    .unwrap();
    let bus = bus_of(&text).unwrap();
    bus.validate().unwrap();
    assert_eq!(bus, BusConfig::default());
    BusMap::new(bus).unwrap();
}

#[test]
fn unknown_keys_and_bad_values_are_rejected_with_the_field() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../configs/excavator-22t.toml"
    ))
    .unwrap();
    // An unknown key inside a sub-table.
    let typo = text.replace(
        "counts_per_rev = 16384",
        "counts_per_rev = 16384\ncount_per_rev = 1",
    );
    let e = bus_of(&typo).unwrap_err();
    assert!(e.contains("count_per_rev"), "{e}");
    // An unknown enum value.
    let kind = text.replacen("message = \"ssi2\"", "message = \"ssi3\"", 1);
    let e = bus_of(&kind).unwrap_err();
    assert!(e.contains("ssi3"), "{e}");
    // Parses, but validation names the field and the value.
    let dup = text.replace("arm_section = 2", "arm_section = 1");
    let err = bus_of(&dup).unwrap().validate().unwrap_err().to_string();
    assert!(
        err.contains("bus.valves.arm_section") && err.contains("= 1"),
        "{err}"
    );
    // A missing key is an error, not a silent default.
    let missing = text.replace("fail_safe = \"block\"", "");
    assert!(bus_of(&missing).unwrap_err().contains("fail_safe"));
}
