//! The request decoder: any bytes decode to a request or an error, and a
//! decoded request's embeddings and config convert or fail cleanly.

use litee::service::protocol::{decode, Header, Request};

fn main() {
    afl::fuzz!(|data: &[u8]| {
        let _ = decode::<Header>(data);
        if let Ok(request) = decode::<Request>(data) {
            if let Some(embeddings) = &request.embeddings {
                if let Ok((rows, dim)) = embeddings.shape_checked() {
                    // The fuzzer's inputs are small, so the values are too.
                    let (r, d, values) = embeddings.to_f64().unwrap();
                    assert_eq!((r, d, values.len()), (rows, dim, rows * dim));
                }
            }
            if let Some(config) = &request.config {
                let _ = config.to_config().map(|c| c.validate());
            }
        }
    });
}
