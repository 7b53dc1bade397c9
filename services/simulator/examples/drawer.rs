use cotbus_simulator::{env::NOOP, suite, Env, Suite};
fn main() {
    let task = suite::task(Suite::Goal, 0).unwrap();
    let mut env = Env::new(task).unwrap();
    env.reset(0);
    println!("after reset {:?}", env.joint_qpos("wooden_cabinet_1_middle"));
    env.set_state(&[], &[("wooden_cabinet_1_middle", 0.01)]);
    println!("set 0.01 {:?}", env.joint_qpos("wooden_cabinet_1_middle"));
    env.apply(&NOOP);
    println!("1 step {:?}", env.joint_qpos("wooden_cabinet_1_middle"));
    env.set_state(&[], &[("wooden_cabinet_1_middle", -0.1)]);
    println!("set -0.1 {:?}", env.joint_qpos("wooden_cabinet_1_middle"));
    for _ in 0..5 {
        env.apply(&NOOP);
    }
    println!("after 5 {:?}", env.joint_qpos("wooden_cabinet_1_middle"));
    println!("contacts {:?}", env.contacts().iter().filter(|c| c.0 > 5 || c.1 > 5).collect::<Vec<_>>());
    println!("{:?}", env.body_pos("wooden_cabinet_1_middle"));
}
