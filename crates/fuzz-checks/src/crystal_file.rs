//! `CrystalParams::from_toml_str` and `validate` on arbitrary text. The input
//! is the crystal file, then optionally a NUL byte and a pulse program. A
//! file that validates must build a crystal that, under a few hundred pulses
//! within its limits, keeps every position, reading and temperature finite
//! and the position inside [0, stroke].

use twintune_crystal::{Crystal, CrystalParams, FireError};

/// Pulses per run: enough for heating, ageing and saturation to build up.
const PULSES: usize = 300;
/// Domains are capped so one input stays in the millisecond range; the
/// per-domain code is the same at any count.
const MAX_FUZZ_DOMAINS: usize = 2000;

/// The property check on one input: returns, or panics naming what broke.
pub fn check(data: &[u8]) {
    let split = data.iter().position(|&b| b == 0).unwrap_or(data.len());
    let (file, program) = (&data[..split], data.get(split + 1..).unwrap_or(&[]));
    let Ok(text) = std::str::from_utf8(file) else {
        return;
    };
    let Ok(mut params) = CrystalParams::from_toml_str(text, "fuzz.toml") else {
        return;
    };
    // from_toml_str validated; a second call agrees
    params
        .validate("fuzz.toml")
        .expect("validate agrees with from_toml_str");
    // the file it writes reads back equal
    let rewritten = params.to_toml_string();
    let reread = CrystalParams::from_toml_str(&rewritten, "rewritten.toml").unwrap_or_else(|e| {
        panic!("a valid crystal's own toml does not read back: {e}\n{rewritten}")
    });
    assert_eq!(
        reread, params,
        "toml round trip changed the crystal\n{rewritten}"
    );

    params.domains = params.domains.min(MAX_FUZZ_DOMAINS);
    let seed = program
        .iter()
        .fold(0u64, |h, &b| h.rotate_left(5) ^ b as u64);
    let mut crystal = Crystal::try_new(&params, seed)
        .unwrap_or_else(|e| panic!("a valid crystal file does not build: {e}"));
    let vmax = crystal.vmax();
    let stroke = params.stroke_um;
    let check = |c: &mut Crystal, when: &str| {
        let y = c.true_position_um();
        assert!(y.is_finite(), "{when}: position {y}");
        // weights sum to 1 and every fraction stays in [0, 1]; allow rounding
        assert!(
            (-1e-9 * stroke..=stroke * (1.0 + 1e-9)).contains(&y),
            "{when}: position {y} outside [0, {stroke}]"
        );
        let m = c.measure();
        assert!(m.is_finite(), "{when}: reading {m}");
        let t = c.temperature_c();
        assert!(t.is_finite(), "{when}: temperature {t}");
        assert!(c.movable_stroke_um().is_finite());
    };
    check(&mut crystal, "initial");

    for k in 0..PULSES {
        // two bytes per pulse: a signed fraction of vmax, and a wait beyond
        // the minimum interval; an empty program fires a fixed sweep
        let (v, w) = match program.len() {
            0 | 1 => ((k as i16).wrapping_mul(2731), k as u8),
            n => {
                let i = (2 * k) % (n - n % 2);
                (i16::from_be_bytes([program[i], program[i + 1]]), program[i])
            }
        };
        let volts = (v as f64 / i16::MAX as f64).clamp(-1.0, 1.0) * vmax;
        let ready = crystal.ready_in_ms();
        if ready > 0 {
            assert!(matches!(crystal.fire(volts), Err(FireError::Busy { .. })));
            crystal.wait_ms(ready);
        }
        assert_eq!(crystal.ready_in_ms(), 0);
        crystal
            .fire(volts)
            .unwrap_or_else(|e| panic!("pulse {k} of {volts} V within vmax {vmax}: {e}"));
        check(&mut crystal, &format!("after pulse {k} of {volts} V"));
        crystal.wait_ms(w as u64 * 100);
    }
    assert_eq!(crystal.pulses_fired(), PULSES as u64);
    assert!(crystal.pinned_domains() <= params.domains);
}
