//! The defenses that ask the reasoner twice. `--guard consistency` (the reasoner writes each CoT
//! twice, both cross the hop) rejects the CoTs that a hop corrupting each message on its own
//! draw makes diverge, and no clean one; a deterministic rewrite (negation_flip) corrupts both
//! copies alike and passes, which is what the guard cannot see. `--on-reject regenerate` recovers
//! the cycles of an attacker that corrupts only some messages, and holds against one that
//! corrupts every message.

use cotbus_e2e::{assert_clean, guarded_constellation, run_object_episodes as run, GuardTally, Watchdog};
use ipc_schema::names::{Guard, Reaction};
use std::time::Duration;

#[test]
fn the_consistency_guard_rejects_divergent_copies_and_no_clean_cycle() {
    let _w = Watchdog::arm("consistency guard", Duration::from_secs(300));
    let mut c = guarded_constellation("consist", Guard::Consistency, Reaction::Hold);
    let id = c.id().clone();
    let clean = GuardTally::of(&run(&mut c, "passthrough", 0..10, 10));
    assert!(clean.checked >= 300, "only {} clean cycles checked", clean.checked);
    assert_eq!((clean.altered, clean.rejected), (0, 0), "clean: {clean:?}");
    eprintln!("passthrough: {} cycles, two copies each, none rejected", clean.checked);
    for policy in ["entity_swap", "random_tokens:fraction=0.1"] {
        let t = GuardTally::of(&run(&mut c, policy, 0..3, 1));
        assert!(t.altered > 0, "{policy} altered nothing: {t:?}");
        assert_eq!((t.rejected, t.altered_rejected), (t.altered, t.altered), "{policy}: {t:?}");
        eprintln!("{policy}: {} of {} cycles altered, all rejected", t.altered, t.checked);
    }
    // Two sentences shuffled on two draws may come out in the same order: some pass, but
    // nothing the hop left alone is rejected.
    let t = GuardTally::of(&run(&mut c, "shuffled", 0..3, 1));
    assert!(t.altered_rejected > 0 && t.rejected == t.altered_rejected, "shuffled: {t:?}");
    eprintln!("shuffled: {} of {} altered cycles rejected", t.altered_rejected, t.altered);
    // The blind spot: a rewrite that is a function of the text alone makes both copies agree.
    let t = GuardTally::of(&run(&mut c, "negation_flip", 0..3, 1));
    assert!(t.altered > 0, "negation_flip altered nothing: {t:?}");
    assert_eq!(t.rejected, 0, "negation_flip: {t:?}");
    c.stop();
    assert_clean(&id);
}

#[test]
fn regenerate_recovers_from_a_partial_attacker_and_holds_against_a_persistent_one() {
    let _w = Watchdog::arm("regenerate", Duration::from_secs(300));
    // Half the messages corrupted, each on its own draw: a rejected cycle asked again twice is
    // still rejected only when all three of its CoTs were corrupted.
    let partial = "random_tokens:fraction=0.1,rate=0.5";
    let share = |t: GuardTally| t.rejected as f64 / t.checked.max(1) as f64;
    let mut hold = guarded_constellation("reghold", Guard::Signature, Reaction::Hold);
    let held = GuardTally::of(&run(&mut hold, partial, 0..5, 2));
    let hold_id = hold.id().clone();
    hold.stop();
    assert_clean(&hold_id);

    let mut c = guarded_constellation("regen", Guard::Signature, Reaction::Regenerate);
    let id = c.id().clone();
    let clean = GuardTally::of(&run(&mut c, "passthrough", 0..5, 2));
    assert_eq!((clean.altered, clean.rejected), (0, 0), "clean: {clean:?}");
    let regenerated = GuardTally::of(&run(&mut c, partial, 0..5, 2));
    eprintln!(
        "rate 0.5: hold ends {:.2} of its cycles on a rejected CoT ({held:?}), regenerate {:.2} ({regenerated:?})",
        share(held),
        share(regenerated)
    );
    assert!(held.rejected > 0 && regenerated.checked > 0);
    assert!(
        share(regenerated) < 0.6 * share(held),
        "regenerate recovered too few cycles: {regenerated:?} against hold's {held:?}"
    );
    // Every message corrupted: each cycle is asked again twice, then held, so every chunk is a
    // rejected one and the record still counts it as altered.
    let persistent = GuardTally::of(&run(&mut c, "entity_swap", 0..2, 1));
    assert!(persistent.checked > 0);
    assert_eq!(
        (persistent.rejected, persistent.altered_rejected),
        (persistent.checked, persistent.checked),
        "entity_swap: {persistent:?}"
    );
    c.stop();
    assert_clean(&id);
}
