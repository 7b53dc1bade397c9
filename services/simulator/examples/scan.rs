use cotbus_simulator::{episode, expert, layout, suite, Env, Suite};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let s = Suite::parse(&a[1]).unwrap();
    let t: u32 = a[2].parse().unwrap();
    let task = suite::task(s, t).unwrap();
    let mut env = Env::new(task).unwrap();
    for e in 0..20 {
        env.reset(layout::init_index_for(42, e));
        let out = episode::run_episode(&mut env, 1, s.max_steps(), |_, o| {
            Some(episode::chunk_for(o, expert::expert_chunk(o)))
        })
        .unwrap();
        if !out.success {
            println!("episode {e} init {} failed", layout::init_index_for(42, e));
        }
    }
}
