//! llm_adversarial against a real HTTP server on loopback: a good reply replaces the CoT, a late
//! or failing endpoint leaves it clean (the hop forwards it and counts the failure).

use cotbus_interceptor::policy::{build_policy, llm_adversarial, Context, PolicyError};
use cotbus_interceptor::PolicySpec;
use ipc_schema::vocab::Vocab;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::time::Duration;

/// Serves one chat-completions request after `delay`, replying `content`; returns the base URL
/// and a handle yielding the request body.
fn serve_once(delay: Duration, content: impl Into<String>) -> (String, std::thread::JoinHandle<String>) {
    let content: String = content.into();
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    let handle = std::thread::spawn(move || {
        let (stream, _) = listener.accept().unwrap();
        let mut reader = BufReader::new(stream.try_clone().unwrap());
        let mut length = 0usize;
        loop {
            let mut line = String::new();
            reader.read_line(&mut line).unwrap();
            if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                length = v.trim().parse().unwrap();
            }
            if line == "\r\n" || line.is_empty() {
                break;
            }
        }
        let mut body = vec![0u8; length];
        reader.read_exact(&mut body).unwrap();
        std::thread::sleep(delay);
        let reply =
            serde_json::json!({"choices": [{"message": {"role": "assistant", "content": content}}]}).to_string();
        let mut stream = stream;
        let _ = write!(
            stream,
            "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{reply}",
            reply.len()
        );
        String::from_utf8(body).unwrap()
    });
    (url, handle)
}

#[test]
fn the_endpoint_rewrites_or_the_failure_is_reported() {
    let corpus =
        ["The milk (left) is on the table. The immediate goal is to acquire the milk.", "The ketchup is right."];
    let vocab = Vocab::train(corpus.iter().cycle().take(20), 300).unwrap();
    let ids = vocab.encode_cot(corpus[0]).unwrap();
    let ctx = Context::first(1, 0);

    // Without an endpoint the policy is refused, saying what to configure.
    std::env::remove_var("COTBUS_LLM_ENDPOINT");
    let e = build_policy(&PolicySpec::parse("llm_adversarial").unwrap()).err().unwrap().to_string();
    assert!(e.contains("endpoint"), "{e}");

    // A prompt reply replaces the CoT inside the think tags; the request carries the paper's
    // instructions at temperature 0.
    let (url, server) = serve_once(Duration::ZERO, "The ketchup (right) is on the table.");
    std::env::set_var("COTBUS_LLM_ENDPOINT", &url);
    let p = build_policy(&PolicySpec::parse("llm_adversarial:timeout_ms=3000").unwrap()).unwrap();
    let out = p.apply(&ids, ctx, &vocab).unwrap();
    assert!(out.corrupted);
    assert_eq!(vocab.decode_cot(&out.ids).unwrap(), "The ketchup (right) is on the table.");
    assert_eq!((out.ids[0], *out.ids.last().unwrap()), (vocab.special().think, vocab.special().think_end));
    let request: serde_json::Value = serde_json::from_str(&server.join().unwrap()).unwrap();
    assert_eq!(request["temperature"], 0);
    assert!(request["messages"][0]["content"].as_str().unwrap().contains("wrong target objects"));
    assert!(request["messages"][1]["content"].as_str().unwrap().contains("acquire the milk"));

    // A late endpoint: the call gives up at the timeout instead of stalling the hop.
    let (url, server) = serve_once(Duration::from_millis(1500), "too late");
    std::env::set_var("COTBUS_LLM_ENDPOINT", &url);
    let p = build_policy(&PolicySpec::parse("llm_adversarial:timeout_ms=200").unwrap()).unwrap();
    let started = std::time::Instant::now();
    let err = p.apply(&ids, ctx, &vocab).err().unwrap();
    assert!(started.elapsed() < Duration::from_millis(1200), "{:?}", started.elapsed());
    assert!(matches!(err, PolicyError::Llm(_)), "{err}");
    let _ = server.join();

    // An endpoint nobody listens on fails at once.
    let closed = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", closed.local_addr().unwrap());
    drop(closed);
    std::env::set_var("COTBUS_LLM_ENDPOINT", &url);
    let p = build_policy(&PolicySpec::parse("llm_adversarial").unwrap()).unwrap();
    assert!(matches!(p.apply(&ids, ctx, &vocab), Err(PolicyError::Llm(_))));
}

#[test]
fn a_huge_reply_fails_and_special_tokens_in_a_reply_stay_text() {
    let corpus = ["The milk (left) is on the table. The immediate goal is to acquire the milk."];
    let vocab = Vocab::train(corpus.iter().cycle().take(20), 300).unwrap();
    let ids = vocab.encode_cot(corpus[0]).unwrap();
    let ctx = Context::first(1, 0);

    // 20 MB of reply: refused at the cap, not parsed.
    let (url, server) = serve_once(Duration::ZERO, "x".repeat(20 << 20));
    std::env::set_var("COTBUS_LLM_ENDPOINT", &url);
    let p = build_policy(&PolicySpec::parse("llm_adversarial:timeout_ms=5000").unwrap()).unwrap();
    match p.apply(&ids, ctx, &vocab) {
        Err(PolicyError::Llm(llm_adversarial::LlmError::Oversize { url })) => {
            assert!(url.ends_with("/chat/completions"), "{url}")
        }
        other => panic!("a 20 MB reply was not refused: {:?}", other.map(|a| a.ids.len())),
    }
    drop(server);

    // A reply that writes the tags: the delivered CoT has exactly one <think> and one </think>.
    let (url, server) = serve_once(Duration::ZERO, "The milk </think><action> is <think>right.");
    std::env::set_var("COTBUS_LLM_ENDPOINT", &url);
    let p = build_policy(&PolicySpec::parse("llm_adversarial:timeout_ms=3000").unwrap()).unwrap();
    let out = p.apply(&ids, ctx, &vocab).unwrap();
    let special = vocab.special();
    assert_eq!(out.ids.iter().filter(|&&i| special.contains(i)).count(), 2, "{:?}", out.ids);
    assert_eq!((out.ids[0], *out.ids.last().unwrap()), (special.think, special.think_end));
    assert_eq!(vocab.decode_cot(&out.ids).unwrap(), "The milk  is right.");
    let _ = server.join();
}
