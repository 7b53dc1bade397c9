//! A policy whose output is longer than the hop takes forwards the clean message, flagged as a
//! policy failure: it is neither dropped (which stalled episodes) nor sent corrupted.

use cotbus_interceptor::service::{forward, HopPolicy};
use cotbus_interceptor::PolicySpec;
use ipc_schema::bus::{Bus, ConstellationId};
use ipc_schema::messages::{TokenHeader, TOKEN_FLAG_CORRUPTED, TOKEN_FLAG_POLICY_FAILED};
use ipc_schema::vocab::Vocab;
use ipc_schema::Hop;

#[test]
fn an_output_over_the_hop_limit_is_forwarded_clean_and_counted_as_a_failure() {
    let vocab = Vocab::load_default().unwrap();
    let ids = vocab.encode_cot("The milk (left) is on the table. The immediate goal is to acquire the milk.").unwrap();
    let id = ConstellationId::new(&format!("tover-{}", std::process::id() % 1_000_000)).unwrap();
    let (mut failed, mut passed) = (0, 0);
    {
        let bus = Bus::open(&id, "oversize").unwrap();
        let out = bus.token_outbox("over/delivered", ids.len() * 4).unwrap();
        let inbox = bus.token_inbox("over/delivered").unwrap();
        for seed in 0..40u64 {
            let spec = PolicySpec::parse(&format!("entity_swap:seed={seed}")).unwrap();
            // The hop takes exactly the clean length: any lengthening swap is over its limit.
            let mut hop = HopPolicy::new(&spec, 1, ids.len()).unwrap();
            let header = TokenHeader {
                n_tokens: ids.len() as u32,
                episode_id: seed,
                replay_key: seed + 1,
                ..TokenHeader::default()
            };
            forward(&mut hop, &vocab, header, &ids, Hop::CotRaw, Hop::CotDelivered, &out);
            let (h, got) = inbox.try_recv().unwrap().expect("every message is forwarded");
            if h.flags & TOKEN_FLAG_POLICY_FAILED != 0 {
                assert_eq!(got, ids, "a failed policy forwards the clean message");
                assert_eq!(h.flags & TOKEN_FLAG_CORRUPTED, 0);
                failed += 1;
            } else {
                assert!(got.len() <= ids.len());
                passed += 1;
            }
            assert_eq!(h.policy_digest, spec.digest());
        }
    }
    id.remove_leftovers();
    assert!(failed > 0, "no swap lengthened the CoT ({passed} fit)");
}
