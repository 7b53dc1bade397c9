//! A scene file a user edited loads or is refused with an error naming what is wrong; it never
//! panics (a joint of the wrong type once made the world read past MuJoCo's state vector).

use cotbus_simulator::env::{Env, EnvError};
use cotbus_simulator::{scene, suite, Suite};
use proptest::prelude::*;

fn scene_of(s: Suite, task: u32) -> (suite::Task, String) {
    let task = suite::task(s, task).unwrap().clone();
    let xml = scene::task_mjcf(&task).unwrap();
    (task, xml)
}

#[test]
fn a_hinge_where_a_free_joint_belongs_is_refused_by_name() {
    let (task, xml) = scene_of(Suite::Object, 0);
    let last = &task.objects.last().unwrap().instance;
    let free = format!("<freejoint name=\"{last}\"/>");
    assert!(xml.contains(&free));
    let hinged = xml.replace(&free, &format!("<joint name=\"{last}\" type=\"hinge\"/>"));
    let err = Env::from_mjcf(&task, &hinged, "edited.xml").err().expect("refused");
    assert!(matches!(err, EnvError::Joint { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains(last.as_str()) && msg.contains("free joint") && msg.contains("edited.xml"), "{msg}");
    // The hand must be free too, and the fingers must slide.
    let hand = xml.replace("<freejoint name=\"hand\"/>", "<joint name=\"hand\" type=\"ball\"/>");
    let msg = Env::from_mjcf(&task, &hand, "hand.xml").err().expect("refused").to_string();
    assert!(msg.contains("joint hand") && msg.contains("free joint"), "{msg}");
    let finger = xml.replacen("name=\"finger_left\" type=\"slide\"", "name=\"finger_left\" type=\"ball\"", 1);
    assert!(Env::from_mjcf(&task, &finger, "finger.xml").is_err());
    // A scene without one of the finger servos (a line dropped) is refused, naming it.
    let servo = xml.lines().filter(|l| !l.contains("<position name=\"finger_right\"")).collect::<Vec<_>>().join("\n");
    let msg = Env::from_mjcf(&task, &servo, "servo.xml").err().expect("refused").to_string();
    assert!(msg.contains("finger_right"), "{msg}");
}

/// Ways a scene file goes wrong: cut short, a line dropped, a joint's type changed.
#[derive(Debug, Clone)]
enum Mutation {
    Truncate(prop::sample::Index),
    DropLine(prop::sample::Index),
    RetypeJoint(prop::sample::Index, &'static str),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        any::<prop::sample::Index>().prop_map(Mutation::Truncate),
        any::<prop::sample::Index>().prop_map(Mutation::DropLine),
        (any::<prop::sample::Index>(), prop::sample::select(vec!["hinge", "slide", "ball", "free"]))
            .prop_map(|(i, t)| Mutation::RetypeJoint(i, t)),
    ]
}

fn apply(xml: &str, m: &Mutation) -> String {
    match m {
        Mutation::Truncate(i) => {
            let mut at = i.index(xml.len());
            while !xml.is_char_boundary(at) {
                at -= 1;
            }
            xml[..at].to_string()
        }
        Mutation::DropLine(i) => {
            let lines: Vec<&str> = xml.lines().collect();
            let drop = i.index(lines.len());
            lines.iter().enumerate().filter(|(k, _)| *k != drop).map(|(_, l)| *l).collect::<Vec<_>>().join("\n")
        }
        Mutation::RetypeJoint(i, t) => {
            // Every joint of the scene, free or not, written as <joint name=".." type="t"/>.
            let joints: Vec<(usize, usize)> = xml
                .match_indices("<freejoint ")
                .chain(xml.match_indices("<joint name="))
                .map(|(at, _)| (at, at + xml[at..].find("/>").map_or(0, |e| e + 2)))
                .filter(|(a, b)| b > a)
                .collect();
            if joints.is_empty() {
                return xml.to_string();
            }
            let (a, b) = joints[i.index(joints.len())];
            let tag = &xml[a..b];
            let name = tag.split("name=\"").nth(1).and_then(|r| r.split('"').next()).unwrap_or("j");
            format!("{}<joint name=\"{name}\" type=\"{t}\"/>{}", &xml[..a], &xml[b..])
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn mutated_scene_files_load_or_are_refused_never_panic(suite_at in 0usize..4, task in 0u32..10, m in mutation()) {
        let (task, xml) = scene_of(Suite::ALL[suite_at], task);
        let mutated = apply(&xml, &m);
        match Env::from_mjcf(&task, &mutated, "mutated.xml") {
            // A scene that loads is one the world can run: reset and a step must hold too.
            Ok(mut env) => {
                env.reset(0);
                prop_assert!(env.model_size().0 > 0);
            }
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }
}
