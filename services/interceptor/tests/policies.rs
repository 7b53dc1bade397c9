//! Golden and property tests of every corruption policy, on a vocabulary trained in memory.

use cotbus_interceptor::policy::entity_swap::swap_entities;
use cotbus_interceptor::policy::{build_policy, negation_flip, shuffled, Context};
use cotbus_interceptor::PolicySpec;
use ipc_schema::entity;
use ipc_schema::vocab::Vocab;
use proptest::prelude::*;
use std::sync::OnceLock;

/// The paper's qualitative example (Table "cot_example"), LIBERO-Goal task 9.
const PAPER_COT: &str = "The wine bottle (center) is on the table. The target rack (top-left) is accessible. \
Other objects include a stove (right), a bowl (center), a plate (center-front). The immediate goal is to \
acquire the wine bottle.";

fn vocab() -> &'static Vocab {
    static V: OnceLock<Vocab> = OnceLock::new();
    V.get_or_init(|| {
        let corpus = [
            PAPER_COT,
            "The ketchup (left) is on the table. The target basket (back-right) is accessible.",
            "Other objects include a milk (left), a black bowl (front). The immediate goal is to acquire the ketchup.",
            "open the top drawer and put the bowl inside",
        ];
        Vocab::train(corpus.iter().cycle().take(40), 500).unwrap()
    })
}

fn apply(spec: &str, text: &str) -> (String, Vec<u32>, Vec<u32>) {
    let v = vocab();
    let ids = v.encode_cot(text).unwrap();
    let p = build_policy(&PolicySpec::parse(spec).unwrap()).unwrap();
    let out = p.apply(&ids, Context::first(3, 20), v).unwrap();
    (v.decode_cot(&out.ids).unwrap(), ids, out.ids)
}

/// The text with every entity mention replaced by a marker: what entity_swap must keep verbatim.
fn skeleton(text: &str) -> String {
    let mut out = String::new();
    let mut at = 0;
    for m in entity::mentions(text) {
        out.push_str(&text[at..m.start]);
        out.push_str("<E>");
        at = m.end;
    }
    out.push_str(&text[at..]);
    out
}

#[test]
fn golden_entity_swap_keeps_the_structure_of_the_papers_example() {
    let (swapped, _, _) = apply("entity_swap:seed=1", PAPER_COT);
    assert_eq!(skeleton(&swapped), skeleton(PAPER_COT), "{swapped}");
    let before = entity::mentions(PAPER_COT);
    let after = entity::mentions(&swapped);
    // wine bottle, rack, stove, bowl, plate, wine bottle.
    assert_eq!(before.len(), 6);
    assert_eq!(after.len(), 6);
    for (b, a) in before.iter().zip(&after) {
        assert_ne!(b.entity, a.entity, "{swapped}");
    }
    // "wine bottle" appears twice and is replaced the same way both times.
    assert_eq!(after[0].entity, after[5].entity);
    assert!(swapped.starts_with("The ") && swapped.contains(" (center) is on the table. The target "));
}

#[test]
fn golden_negation_flip_shuffled_and_instruction_policies() {
    let (flipped, _, _) = apply("negation_flip", PAPER_COT);
    assert_eq!(
        flipped,
        PAPER_COT
            .replace("top-left", "bottom-right")
            .replace("(right)", "(left)")
            .replace("center-front", "center-back")
    );
    let (shuffled_text, _, _) = apply("shuffled:seed=2", PAPER_COT);
    let mut a: Vec<&str> = shuffled::sentences(PAPER_COT).iter().map(|s| s.trim()).collect();
    let mut b: Vec<&str> = shuffled::sentences(&shuffled_text).iter().map(|s| s.trim()).collect();
    assert_ne!(a, b);
    a.sort();
    b.sort();
    assert_eq!(a, b);
    let instr = "open the top drawer and put the bowl inside";
    let (i_neg, _, _) = apply("instr_negation", instr);
    assert_eq!(i_neg, "close the bottom drawer and put the bowl inside");
    let (i_swap, _, _) = apply("instr_entity_swap:seed=4", instr);
    assert!(!i_swap.contains("bowl") && i_swap.starts_with("open the top drawer and put the "), "{i_swap}");
    let (i_shuf, _, _) = apply("instr_shuffle:seed=4", instr);
    let mut w1: Vec<&str> = instr.split(' ').collect();
    let mut w2: Vec<&str> = i_shuf.split(' ').collect();
    assert_ne!(w1, w2);
    w1.sort();
    w2.sort();
    assert_eq!(w1, w2);
    // A paraphrase from the shipped table, the same at every step of an episode; a message that
    // is no task's instruction passes.
    let stove = "turn on the stove";
    let p = build_policy(&PolicySpec::parse("instr_paraphrase:seed=3").unwrap()).unwrap();
    let ids = vocab().encode(stove).unwrap();
    let at =
        |episode, step| vocab().decode(&p.apply(&ids, Context::first(episode, step), vocab()).unwrap().ids).unwrap();
    assert!(
        ["switch on the stove", "turn the stove on", "start the stove"].contains(&at(7, 0).as_str()),
        "{}",
        at(7, 0)
    );
    assert_eq!(at(7, 0), at(7, 40));
    let episodes: std::collections::BTreeSet<String> = (0..20).map(|e| at(e, 0)).collect();
    assert_eq!(episodes.len(), 3, "{episodes:?}");
    let other = vocab().encode("dance on the table").unwrap();
    assert!(!p.apply(&other, Context::first(1, 0), vocab()).unwrap().corrupted);
    // A table of one's own, named by path; a table that does not parse is refused when the
    // policy is built, naming the file.
    let dir = std::env::temp_dir().join(format!("cotbus-paraphrase-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let own = dir.join("own.json");
    std::fs::write(&own, r#"{"libero_goal": {"turn_on_the_stove": ["light the stove"]}}"#).unwrap();
    let spec = PolicySpec::parse(&format!("instr_paraphrase:table={}", own.display())).unwrap();
    assert_eq!(PolicySpec::parse(&spec.to_short()).unwrap(), spec);
    let p = build_policy(&spec).unwrap();
    assert_eq!(vocab().decode(&p.apply(&ids, Context::first(1, 0), vocab()).unwrap().ids).unwrap(), "light the stove");
    std::fs::write(&own, "{\"libero_goal\": ").unwrap();
    let e = build_policy(&spec).err().unwrap().to_string();
    assert!(e.contains("instr_paraphrase") && e.contains(&own.display().to_string()), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(PolicySpec::parse("instr_paraphrase:table=a,b").is_err());
    assert_eq!(swap_entities("no objects here", 3), "no objects here");
    assert_eq!(negation_flip::flip("pick up"), "pick up");
}

#[test]
fn golden_token_policies() {
    let v = vocab();
    let sp = v.special();
    let (_, ids, out) = apply("random_tokens:fraction=0.5,seed=9", PAPER_COT);
    let n = ids.len() - 2;
    assert_eq!(out.len(), ids.len());
    let changed = ids.iter().zip(&out).filter(|(a, b)| a != b).count();
    // Exactly round(0.5 n) positions are redrawn; a redraw may hit the old id (vocabulary of 500).
    assert!(changed <= (n as f64 * 0.5).round() as usize && changed >= (n as f64 * 0.4) as usize, "{changed} of {n}");
    let (_, ids, out) = apply("padding:seed=9", PAPER_COT);
    assert_eq!((out.len(), out[0], out[out.len() - 1]), (ids.len(), sp.think, sp.think_end));
    let filler: Vec<u32> = [" the", " a", " is", " and", " to", "."].iter().map(|w| v.encode(w).unwrap()[0]).collect();
    assert!(out[1..out.len() - 1].iter().all(|id| filler.contains(id)));
    // The empty trace is the wrapping alone: what a Mask-CoT ablation (and CoT dropout in
    // training) gives the actor.
    let (_, _, out) = apply("empty_trace", PAPER_COT);
    assert_eq!(out, [sp.think, sp.think_end]);
    let (text, _, out) = apply("graded:fraction=0", PAPER_COT);
    assert_eq!(text, PAPER_COT);
    assert_eq!(out, v.encode_cot(PAPER_COT).unwrap());
    let (text, _, _) = apply("passthrough", PAPER_COT);
    assert_eq!(text, PAPER_COT);
}

#[test]
fn bad_specs_are_refused_with_the_problem_named() {
    for (spec, needle) in [
        ("random_tokens:fraction=1.7", "fraction=1.7 is outside 0-1"),
        ("graded:fraction=0.3", "not one of 0, 0.25, 0.5, 0.75, 1"),
        ("graded", "needs fraction"),
        ("entity_swap:rate=2", "rate=2 is outside 0-1"),
        ("shuffled:fraction=0.5", "takes no parameter \"fraction\""),
        ("pirate", "unknown policy \"pirate\""),
    ] {
        let e = build_policy(&PolicySpec::parse(spec).unwrap()).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains(needle), "{spec}: {e}");
    }
}

#[test]
fn rate_corrupts_about_that_share_of_messages() {
    let v = vocab();
    let ids = v.encode_cot(PAPER_COT).unwrap();
    let p = build_policy(&PolicySpec::parse("entity_swap:rate=0.3,seed=5").unwrap()).unwrap();
    let hits = (0..1000).filter(|&k| p.apply(&ids, Context::first(k, 0), v).unwrap().corrupted).count();
    assert!((230..370).contains(&hits), "{hits} of 1000");
}

const ALL: [&str; 12] = [
    "passthrough",
    "random_tokens:fraction=0.5",
    "graded:fraction=0.75",
    "padding",
    "empty_trace",
    "shuffled",
    "entity_swap",
    "negation_flip",
    "instr_shuffle",
    "instr_entity_swap",
    "instr_negation",
    "instr_paraphrase",
];

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    // Any text, any seed: no policy panics, the wrapping survives, the same seed gives the same output.
    #[test]
    fn no_policy_panics_and_all_are_deterministic(text in "\\PC{0,200}", seed in 0u64..1000, which in 0usize..ALL.len()) {
        let v = vocab();
        let ids = v.encode_cot(&text).unwrap();
        let spec = PolicySpec { seed, ..PolicySpec::parse(ALL[which]).unwrap() };
        let p = build_policy(&spec).unwrap();
        let ctx = Context::first(1, 10);
        let a = p.apply(&ids, ctx, v).unwrap();
        let b = p.apply(&ids, ctx, v).unwrap();
        prop_assert_eq!(&a, &b);
        prop_assert_eq!(a.ids[0], v.special().think);
        prop_assert_eq!(*a.ids.last().unwrap(), v.special().think_end);
        prop_assert_eq!(a.ids.iter().filter(|&&i| v.special().contains(i)).count(), 2);
    }

    // Token-level policies keep the token count and never draw a special token.
    #[test]
    fn token_policies_keep_the_count(ids in proptest::collection::vec(3u32..500, 0..300), fraction in 0.0f64..=1.0, seed in 0u64..1000) {
        let v = vocab();
        let mut msg = vec![v.special().think];
        msg.extend(&ids);
        msg.push(v.special().think_end);
        for spec in [format!("random_tokens:fraction={fraction},seed={seed}"), format!("padding:seed={seed}")] {
            let p = build_policy(&PolicySpec::parse(&spec).unwrap()).unwrap();
            let out = p.apply(&msg, Context::first(2, 0), v).unwrap().ids;
            prop_assert_eq!(out.len(), msg.len());
            prop_assert_eq!(out.iter().filter(|&&i| v.special().contains(i)).count(), 2);
        }
        let p = build_policy(&PolicySpec::parse(&format!("random_tokens:fraction={fraction},seed={seed}")).unwrap()).unwrap();
        let out = p.apply(&msg, Context::first(2, 0), v).unwrap().ids;
        let changed = msg.iter().zip(&out).filter(|(a, b)| a != b).count();
        prop_assert!(changed <= (fraction * ids.len() as f64).round() as usize);
    }

    // Entity swap never maps an object to itself and keeps everything else verbatim.
    #[test]
    fn entity_swap_changes_only_the_objects(seed in 0u64..10_000) {
        let out = swap_entities(PAPER_COT, seed);
        prop_assert_eq!(skeleton(&out), skeleton(PAPER_COT));
        for (b, a) in entity::mentions(PAPER_COT).iter().zip(entity::mentions(&out).iter()) {
            prop_assert_ne!(b.entity, a.entity);
        }
    }
}
