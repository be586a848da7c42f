//! `litee-server`: the Litee bonus service over ZeroMQ. See `--help`.

fn main() {
    std::process::exit(litee::server::main(std::env::args_os()));
}
