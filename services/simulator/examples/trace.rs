use cotbus_simulator::{episode, expert, layout, suite, Env, Suite};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let s = Suite::parse(&a[1]).unwrap();
    let t: u32 = a[2].parse().unwrap();
    let e: u32 = a.get(3).and_then(|v| v.parse().ok()).unwrap_or(0);
    let task = suite::task(s, t).unwrap();
    let mut env = Env::new(task).unwrap();
    env.reset(layout::init_index_for(42, e));
    let out = episode::run_episode(&mut env, 1, s.max_steps(), |_, o| {
        let view = expert::ObsScene::new(o).unwrap();
        let cur = expert::plan(&view).into_iter().find(|(_, d)| !d);
        println!(
            "step {:3} eef {:?} grip {:.3} fq {:?} sub {:?}",
            o.step,
            o.eef_pos.map(|v| (v * 1000.0).round() / 1000.0),
            o.gripper[0] + o.gripper[1],
            &o.fixture_qpos[..4].iter().map(|v| (v * 1000.0).round() / 1000.0).collect::<Vec<_>>(),
            cur.map(|c| format!("{:?}", c.0)).unwrap_or_default().chars().take(150).collect::<String>()
        );
        for (i, en) in o.entities().iter().enumerate().take(4) {
            print!("   [{i}] {:?}", en.pos.map(|v| (v * 1000.0).round() / 1000.0));
        }
        println!();
        Some(episode::chunk_for(o, expert::expert_chunk(o)))
    });
    println!("{out:?}");
}
